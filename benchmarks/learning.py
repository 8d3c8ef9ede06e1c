#!/usr/bin/env python
"""Time the preference learners against the reference's timings (REFERENCE B3, B4-bis).

    python benchmarks/learning.py                       # everything (a few minutes on 2 busy cores)
    python benchmarks/learning.py --sizes 1000 10000    # skip the 100k runs
    python benchmarks/learning.py --only mdp100-tabular --json out.json

Settings (γ = 0.999, noiseless regret labels from our exact labeler, seed 0):

* ``mdp100-tabular``: the reference's MDP_100 (10×5, ``../shared/data/reference_mdps/MDP_100.json``),
  200 (s, a) parameters. The partial-return model learns Â* (reference units U1, U2: 1000 full-batch
  steps, LR 2); the regret model learns a tabular r̂ with successor features over Π (U3, U4: 800 and
  4000 steps of a 512-pair minibatch, LR 0.5). Our runs use **full batch** (N pairs a step, i.e. the
  same or more work per step) and the same number of steps, and, for the regret units, also the
  reference's 512-pair minibatches (the same work); "ours (default)" uses our defaults.
* ``mdp100-features``: the same MDP with the 6 reward features (no reference timing exists).
* ``delivery-human``: the delivery task, the 1793 human preferences of Privileged-Control, 6 features
  (reference: P_regret 200 it 30.0 s / 5000 it 901.7 s, P_Σr 1000 it 20.1 s / 30000 it 744.6 s).

Every row prints the training time (``learn()`` only, wall clock and the process's CPU time — on a shared
machine the CPU time is the better estimate of the unloaded wall time, since learners run one thread),
the time per optimisation step, the end-to-end
time (labels or loading + policy set + successor features + training + evaluation, without Python
start-up / imports, which the reference's "total" includes at ≈ 3 s), the scaled return, and the
ratio reference / ours for train and end-to-end time where the reference measured the same unit.
The reference ran alone on 2 cores; ours may share the 2 cores with other jobs, so our times are
pessimistic.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, Callable

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from delivery_env import compile_board, delivery_task  # noqa: E402
from delivery_env.board import Board  # noqa: E402
from rlhf.evaluation import PolicyEvaluator  # noqa: E402
from rlhf.labelers import make_synthetic_dataset  # noqa: E402
from rlhf.learners import (  # noqa: E402
    AdvantageLearner,
    ExactRegretLearner,
    PartialReturnLearner,
    PreferenceLearner,
    RegretLearner,
    RewardLearner,
)
from rlhf.models import LinearScore  # noqa: E402
from rlhf.successor_features import generate_policy_set  # noqa: E402

DATA = ROOT.parent / "shared" / "data"

#: Extra constructor arguments of every learner (``--gradient autograd`` sets ``gradient="autograd"``).
LEARNER_KW: dict[str, Any] = {}


@dataclass
class Reference:
    train_s: float
    steps: int
    total_s: float | None = None
    scaled_return: str = ""
    note: str = ""


# REFERENCE B3 / B4-bis: the authors' code run alone on a 2-core Xeon (torch 2.13 CPU), recorded 2026-12.
# Recorded, not measured in this run, so the "×" figures below divide by constants from another day and
# machine load; benchmarks/end_to_end.py --reference PATH measures U1/U3 side by side.
RECORDED_ON = "REFERENCE B3/B4-bis, recorded 2026-12, 2-core Xeon, alone"
REF: dict[str, Reference] = {
    "U1": Reference(10.9, 1000, 30.4, "greedy Â* −0.201, r̂=Â* −2.925"),
    "U2": Reference(165.4, 1000, 171.8, "greedy Â* 1.000, r̂=Â* 1.000"),
    "U3": Reference(21.7, 800, 36.7, "r̂ −2.924", "800 × 512-pair minibatch"),
    "U4": Reference(98.7, 4000, 105.1, "r̂ 1.000", "4000 × 512-pair minibatch"),
    "H-regret-200": Reference(30.0, 200, None, "0.9987"),
    "H-regret-5000": Reference(901.7, 5000, None, "0.9987"),
    "H-pr-1000": Reference(20.1, 1000, None, "0.9950"),
    "H-pr-30000": Reference(744.6, 30000, None, "0.9950"),
}


@dataclass
class Row:
    setting: str
    n_pairs: int
    model: str
    steps: int
    train_s: float
    step_ms: float
    end_to_end_s: float
    train_cpu_s: float
    loss: float
    accuracy: float
    scaled_return: dict[str, float]
    ref: str = ""
    ref_train_s: float | None = None
    ref_step_ms: float | None = None
    ref_total_s: float | None = None
    ref_scaled_return: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def train_ratio(self) -> float | None:
        return None if self.ref_train_s is None else self.ref_train_s / self.train_s

    @property
    def train_cpu_ratio(self) -> float | None:
        return None if self.ref_train_s is None else self.ref_train_s / self.train_cpu_s

    @property
    def e2e_ratio(self) -> float | None:
        return None if self.ref_total_s is None else self.ref_total_s / self.end_to_end_s


def _fmt(x: float | None, spec: str = ".3g") -> str:
    return "—" if x is None else format(x, spec)


def print_row(r: Row) -> None:
    sr = ", ".join(f"{k} {v:.3f}" for k, v in r.scaled_return.items())
    ref = ""
    if r.ref:
        ref = (
            f" | recorded ref {r.ref} ({RECORDED_ON}): train {_fmt(r.ref_train_s)} s ({_fmt(r.ref_step_ms)} ms/step), "
            f"total {_fmt(r.ref_total_s)} s, SR {r.ref_scaled_return} | ×{_fmt(r.train_ratio, '.0f')} train"
            f" (×{_fmt(r.train_cpu_ratio, '.0f')} by CPU time)"
            + (f", ×{_fmt(r.e2e_ratio, '.0f')} end-to-end" if r.e2e_ratio else "")
        )
    print(
        f"{r.setting:16s} N={r.n_pairs:<6d} {r.model:34s} steps {r.steps:5d}  train {r.train_s:7.2f} s "
        f"({r.step_ms:7.2f} ms/step; CPU {r.train_cpu_s:6.2f} s)  e2e {r.end_to_end_s:7.2f} s  loss {r.loss:.4f} acc {r.accuracy:.3f}  "
        f"SR {sr}{ref}",
        flush=True,
    )


def _evaluate(learner: PreferenceLearner[Any], ev: PolicyEvaluator) -> dict[str, float]:
    if isinstance(learner, AdvantageLearner):
        return {
            "greedy Â*": ev.scaled_return(learner.greedy_policy()),
            "r̂=Â*": ev.scaled_return(learner.policy_from_advantage_as_reward()),
        }
    assert isinstance(learner, RewardLearner)
    return {"r̂": ev.scaled_return(learner.policy())}


def run_unit(
    setting: str,
    model: str,
    dataset: Any,
    data_s: float,
    make: Callable[[], PreferenceLearner[Any]],
    ev: PolicyEvaluator,
    ref_key: str | None = None,
) -> Row:
    t0 = time.perf_counter()
    learner = make()  # policy set + successor features (regret SF), arrays
    t1 = time.perf_counter()
    c1 = time.process_time()
    learner.learn(dataset)
    c2 = time.process_time()
    t2 = time.perf_counter()
    sr = _evaluate(learner, ev)
    t3 = time.perf_counter()
    steps = learner.n_steps_done_
    row = Row(
        setting,
        len(dataset),
        model,
        steps,
        learner.train_time_,
        1e3 * learner.train_time_ / steps,
        data_s + (t3 - t0),
        c2 - c1,
        learner.loss(dataset),
        learner.accuracy(dataset),
        sr,
        extra={"setup_s": t1 - t0, "learn_s": t2 - t1, "eval_s": t3 - t2, "data_s": data_s},
    )
    if isinstance(learner, RegretLearner):
        row.extra["n_policies"] = len(learner.policy_set)
    if isinstance(learner, RewardLearner) and isinstance(learner.reward_score, LinearScore):
        row.extra["weights"] = [round(float(w), 4) for w in learner.weights]
    if ref_key is not None:
        ref = REF[ref_key]
        row.ref, row.ref_train_s, row.ref_total_s = ref_key, ref.train_s, ref.total_s
        row.ref_step_ms, row.ref_scaled_return = 1e3 * ref.train_s / ref.steps, ref.scaled_return
    print_row(row)
    return row


def _mdp100():
    path = DATA / "reference_mdps" / "MDP_100.json"
    if not path.exists():
        return None
    data = json.loads(path.read_text())
    return compile_board(
        Board.from_codes(data["board"]), np.asarray(data["reward_weights"], dtype=np.float64)
    )


def bench_mdp100(sizes: list[int], which: set[str]) -> list[Row]:
    mdp = _mdp100()
    if mdp is None:
        print(f"skip MDP_100: {DATA / 'reference_mdps' / 'MDP_100.json'} not found")
        return []
    ev = PolicyEvaluator.from_mdp(mdp)
    t = time.perf_counter()
    pset = generate_policy_set(
        mdp.transition_sparse,
        mdp.expected_features,
        mdp.terminal_mask,
        mdp.reward_weights,
        np.random.default_rng(0),
    )
    pset_s = time.perf_counter() - t
    print(f"MDP_100: policy set |Π| = {len(pset)} (reference: 9) generated in {pset_s:.2f} s")
    rows: list[Row] = []
    for n in sizes:
        t = time.perf_counter()
        ds = make_synthetic_dataset(mdp, n, np.random.default_rng(0), label_model="regret", noise="noiseless")
        data_s = time.perf_counter() - t
        ref_pr = {1000: "U1", 10000: "U2"}.get(n)
        ref_rg = {1000: "U3", 10000: "U4"}.get(n)
        rg_steps = {1000: 800, 10000: 4000}.get(n, 500)
        if "mdp100-tabular" in which:
            rows.append(
                run_unit(
                    "MDP_100 tabular",
                    "P_Σr → Â* (ref LR 2, 1000 steps)",
                    ds,
                    data_s,
                    lambda: AdvantageLearner(mdp, **LEARNER_KW, learning_rate=2.0, n_steps=1000),
                    ev,
                    ref_pr,
                )
            )
            rows.append(
                run_unit(
                    "MDP_100 tabular",
                    "P_Σr → Â* (ours: default)",
                    ds,
                    data_s,
                    lambda: AdvantageLearner(mdp, **LEARNER_KW),
                    ev,
                    ref_pr,
                )
            )
            rows.append(
                run_unit(
                    "MDP_100 tabular",
                    f"P_regret SF r̂ (LR 0.5, {rg_steps} steps)",
                    ds,
                    data_s + pset_s,
                    partial(
                        RegretLearner,
                        mdp,
                        **LEARNER_KW,
                        features="tabular",
                        policy_set=pset,
                        n_steps=rg_steps,
                    ),
                    ev,
                    ref_rg,
                )
            )
            rows.append(
                run_unit(
                    "MDP_100 tabular",
                    f"P_regret SF r̂ ({rg_steps} × 512 minibatch)",
                    ds,
                    data_s + pset_s,
                    partial(
                        RegretLearner,
                        mdp,
                        **LEARNER_KW,
                        features="tabular",
                        policy_set=pset,
                        n_steps=rg_steps,
                        batch_size=512,
                    ),
                    ev,
                    ref_rg,
                )
            )
            rows.append(
                run_unit(
                    "MDP_100 tabular",
                    "P_regret SF r̂ (ours: default)",
                    ds,
                    data_s + pset_s,
                    lambda: RegretLearner(mdp, **LEARNER_KW, features="tabular", policy_set=pset),
                    ev,
                    ref_rg,
                )
            )
            rows.append(
                run_unit(
                    "MDP_100 tabular",
                    "P_regret exact r̂ (ours: default)",
                    ds,
                    data_s,
                    lambda: ExactRegretLearner(mdp, **LEARNER_KW, features="tabular"),
                    ev,
                )
            )
        if "mdp100-features" in which:
            rows.append(
                run_unit(
                    "MDP_100 6-feat",
                    "P_Σr r̂ (ours: default)",
                    ds,
                    data_s,
                    lambda: PartialReturnLearner(mdp, **LEARNER_KW),
                    ev,
                )
            )
            rows.append(
                run_unit(
                    "MDP_100 6-feat",
                    "P_regret SF r̂ (ours: default)",
                    ds,
                    data_s + pset_s,
                    lambda: RegretLearner(mdp, **LEARNER_KW, policy_set=pset),
                    ev,
                )
            )
            rows.append(
                run_unit(
                    "MDP_100 6-feat",
                    "P_regret exact r̂ (ours: default)",
                    ds,
                    data_s,
                    lambda: ExactRegretLearner(mdp, **LEARNER_KW),
                    ev,
                )
            )
    return rows


def bench_delivery_human(long: bool) -> list[Row]:
    try:
        from delivery_env.human import load_human_condition
    except ImportError:
        print("skip delivery-human: delivery_env.human.load_human_condition not available")
        return []
    folder = DATA / "human"
    if not folder.exists():
        print(f"skip delivery-human: {folder} not found")
        return []
    mdp = compile_board(delivery_task())
    ev = PolicyEvaluator.from_mdp(mdp)
    t = time.perf_counter()
    ds = load_human_condition(folder, "Privileged-Control", mdp)
    data_s = time.perf_counter() - t
    t = time.perf_counter()
    pset = generate_policy_set(
        mdp.transition_sparse,
        mdp.expected_features,
        mdp.terminal_mask,
        mdp.reward_weights,
        np.random.default_rng(0),
    )
    pset_s = time.perf_counter() - t
    print(
        f"delivery: {len(ds)} human pairs (Privileged-Control) loaded in {data_s:.2f} s; "
        f"|Π| = {len(pset)} (reference: 69) in {pset_s:.2f} s"
    )
    rows = [
        run_unit(
            "delivery human",
            "P_regret SF (LR 0.5, 200 steps)",
            ds,
            data_s + pset_s,
            lambda: RegretLearner(mdp, **LEARNER_KW, policy_set=pset, learning_rate=0.5, n_steps=200),
            ev,
            "H-regret-200",
        ),
        run_unit(
            "delivery human",
            "P_regret SF (LR 0.5, 5000 steps)",
            ds,
            data_s + pset_s,
            lambda: RegretLearner(mdp, **LEARNER_KW, policy_set=pset, learning_rate=0.5, n_steps=5000),
            ev,
            "H-regret-5000",
        ),
        run_unit(
            "delivery human",
            "P_regret exact (ours: default)",
            ds,
            data_s,
            lambda: ExactRegretLearner(mdp, **LEARNER_KW),
            ev,
        ),
        run_unit(
            "delivery human",
            "P_Σr (LR 2, 1000 steps)",
            ds,
            data_s,
            lambda: PartialReturnLearner(mdp, **LEARNER_KW, learning_rate=2.0, n_steps=1000),
            ev,
            "H-pr-1000",
        ),
        run_unit(
            "delivery human",
            "P_Σr (ours: default)",
            ds,
            data_s,
            lambda: PartialReturnLearner(mdp, **LEARNER_KW),
            ev,
        ),
    ]
    if long:
        rows.append(
            run_unit(
                "delivery human",
                "P_Σr (LR 2, 30000 steps)",
                ds,
                data_s,
                lambda: PartialReturnLearner(mdp, **LEARNER_KW, learning_rate=2.0, n_steps=30000),
                ev,
                "H-pr-30000",
            )
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000])
    parser.add_argument(
        "--only",
        nargs="+",
        choices=["mdp100-tabular", "mdp100-features", "delivery-human"],
        default=["mdp100-tabular", "mdp100-features", "delivery-human"],
    )
    parser.add_argument("--long", action="store_true", help="also the 30000-step P_Σr human run")
    parser.add_argument(
        "--gradient",
        choices=["auto", "autograd"],
        default="auto",
        help="auto: the hand-derived gradients where a model has them; autograd: always autograd",
    )
    parser.add_argument("--json", type=Path, default=None, help="write the rows as JSON")
    args = parser.parse_args(argv)
    LEARNER_KW["gradient"] = args.gradient
    which = set(args.only)
    rows = bench_mdp100(args.sizes, which) if which & {"mdp100-tabular", "mdp100-features"} else []
    if "delivery-human" in which:
        rows += bench_delivery_human(args.long)
    if args.json is not None:
        from rlhf.io import write_json

        write_json(
            args.json,
            [
                dict(
                    asdict(r),
                    train_ratio=r.train_ratio,
                    train_cpu_ratio=r.train_cpu_ratio,
                    e2e_ratio=r.e2e_ratio,
                )
                for r in rows
            ],
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
