#!/usr/bin/env python
"""End to end, from a loaded MDP to a scaled return, in-process: U1 and U3 (REFERENCE B3) and the
large-scale targets of issue 12, with the reference run side by side when it is available locally.

    python benchmarks/end_to_end.py                                  # ours only (+ recorded reference)
    python benchmarks/end_to_end.py --reference /work/ref-oa         # also run the authors' code, alternating
    python benchmarks/end_to_end.py --only u1 u3 --rounds 3
    python benchmarks/end_to_end.py --only board30 board100 million

Units:

* ``u1``: MDP_100 (``../shared/data/reference_mdps/MDP_100.json``), 1000 noiseless regret labels, P_Σr → Â*
  (tabular, the reference's LR 2 and 1000 full-batch steps), greedy Â* scored by exact evaluation.
* ``u3``: the same labels, P_regret with a tabular r̂: policy set Π, its successor representation, 800
  full-batch steps (the reference: 800 × 512-pair minibatch steps), r̂'s max-entropy policy scored.
* ``board30``: a 30×30 random board: the policy set (the reference's rule: ≤ 100 policies, stop after 100
  duplicates), then successor features (ψ_V and ψ_Q) of 100 policies (Π's plus random stochastic ones).
* ``board100``: a 100×100 random board (10,000 states; ``--board`` sets the side), 1000 noiseless regret
  labels, 6-feature SF regret fit end to end (Π of 20 policies, their successor features, 500 steps),
  r̂'s max-entropy policy scored; timed from the compiled MDP (the board's generation is printed apart).
  The labels and statistics are sparse (``rlhf.labelers.TransitionReward``): the dense ``(S, A, S, K)``
  features would take ≈ 19 GB.
* ``million``: 1M stochastic labels on MDP_100, each fit in a fresh process: P_Σr and SF regret
  (``optimizer="quasi_newton"``), exact regret (the default: its linearised warm start, then Adam, 500
  steps; also with 2 torch threads, without the warm start, and quasi-Newton). Each row: ``learn()`` wall and CPU time (``time.process_time``), the process's peak
  RSS after the dataset was made and after the fit, the final loss and the scaled return of r̂'s
  policy. ``--million-rows`` picks rows.

Each of our units prints wall time, the process's CPU time over the unit and the peak resident memory
of the process so far. With ``--reference PATH`` (a checkout of Stephanehk/Learning-OA-From-Prefs) the
reference's U1/U3 command lines (REFERENCE B3) run as subprocesses in a scratch folder, alternating
with ours, ``--rounds`` times; their time is the children's wall and CPU time minus one measured
interpreter start-up + import of the reference per process (so both sides are "in-process"), and the
measured ratio reference ÷ ours is printed for wall and CPU time. Without it the recorded reference
times (REFERENCE B3, measured alone on a 2-core machine, 2026-12) are printed next to ours, labelled
as recorded, not as a ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from delivery_env import generate_random_board, load_reference_mdp  # noqa: E402
from rlhf.evaluation import PolicyEvaluator  # noqa: E402
from rlhf.labelers import make_synthetic_dataset  # noqa: E402
from rlhf.learners import AdvantageLearner, ExactRegretLearner, PartialReturnLearner, RegretLearner  # noqa: E402
from rlhf.successor_features import generate_policy_set, successor_features  # noqa: E402

MDP_100 = ROOT.parent / "shared" / "data" / "reference_mdps" / "MDP_100.json"

#: REFERENCE B3 (the authors' code alone on a 2-core Xeon, torch 2.13 CPU, 2026-12), seconds:
#: "total" = one process (≈ 3 s interpreter start-up and imports included) + get_scaled_returns for U1.
RECORDED = {
    "u1": {"train": 10.9, "total": 30.4, "note": "REFERENCE B3 U1, recorded 2026-12, 2-core Xeon, alone"},
    "u3": {"train": 21.7, "total": 36.7, "note": "REFERENCE B3 U3, recorded 2026-12, 2-core Xeon, alone"},
}

REF_U1 = [
    "-m learn_advantage.advantage_learning_exp_handler --LR 2 --N_ITERS 1000 --preference_assum pr "
    "--num_prefs 1000 --start_MDP 100 --end_MDP 101 --output_dir_prefix data/results/T1_ --extra_details t1",
    "-m learn_advantage.analysis.get_scaled_returns --checkpoints_of_interest 1000 --preference_assum pr "
    "--num_prefs 1000 --modes deterministic --start_MDP 100 --end_MDP 101 --output_dir_prefix "
    "data/results/T1_ --extra_details t1 --output_dir data/results/scaled/",
]
REF_U3 = [
    "-m learn_advantage.advantage_learning_exp_handler --N_ITERS 200 --preference_assum regret "
    "--num_prefs 1000 --start_MDP 100 --end_MDP 101 --output_dir_prefix data/results/T3_ --extra_details t3",
    "-m learn_advantage.analysis.get_scaled_returns --checkpoints_of_interest 200 --preference_assum regret "
    "--num_prefs 1000 --modes deterministic --start_MDP 100 --end_MDP 101 --output_dir_prefix "
    "data/results/T3_ --extra_details t3 --output_dir data/results/scaled/",
]
REF_IMPORT = (
    "-c 'import learn_advantage.advantage_learning_exp_handler, learn_advantage.analysis.get_scaled_returns'"
)


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def timed(fn: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    t, c = time.perf_counter(), time.process_time()
    out = fn()
    return {"wall_s": time.perf_counter() - t, "cpu_s": time.process_time() - c, "peak_mb": peak_mb(), **out}


def u1() -> dict[str, Any]:
    mdp = load_reference_mdp(MDP_100).compile()
    ev = PolicyEvaluator.from_mdp(mdp)
    ds = make_synthetic_dataset(mdp, 1000, np.random.default_rng(0), label_model="regret", noise="noiseless")
    learner = AdvantageLearner(mdp, learning_rate=2.0, n_steps=1000).learn(ds)
    return {"scaled_return": ev.scaled_return(learner.greedy_policy())}


def u3() -> dict[str, Any]:
    mdp = load_reference_mdp(MDP_100).compile()
    ev = PolicyEvaluator.from_mdp(mdp)
    ds = make_synthetic_dataset(mdp, 1000, np.random.default_rng(0), label_model="regret", noise="noiseless")
    learner = RegretLearner(mdp, features="tabular", n_steps=800).learn(ds)
    return {"scaled_return": ev.scaled_return(learner.policy()), "n_policies": len(learner.policy_set)}


def board30() -> dict[str, Any]:
    mdp = generate_random_board(0, shape=(30, 30)).compile()
    t = time.perf_counter()
    pset = generate_policy_set(
        mdp.transition_sparse,
        mdp.expected_features,
        mdp.terminal_mask,
        mdp.reward_weights,
        np.random.default_rng(0),
    )
    t_pset = time.perf_counter() - t
    # successor features of 100 policies: Π's and random stochastic ones (each its own factorisation)
    rng = np.random.default_rng(1)
    extra = rng.random((100 - len(pset), mdp.n_states, mdp.n_actions)) < 0.5
    extra[..., 0] = True
    policies = np.concatenate([pset.policies, extra / extra.sum(axis=2, keepdims=True)])
    t = time.perf_counter()
    psi_v, psi_q = successor_features(
        mdp.transition_sparse, mdp.expected_features, policies, mdp.terminal_mask
    )
    return {"n_policies_generated": len(pset), "policy_set_s": t_pset, "sf_s": time.perf_counter() - t,
            "sf_policies": len(policies), "psi_mb": (psi_v.nbytes + psi_q.nbytes) / 2**20}  # fmt: skip


BIG_BOARD = [100]


def board100() -> dict[str, Any]:
    n = BIG_BOARD[0]
    c = time.process_time()
    mdp = generate_random_board(0, shape=(n, n)).compile()
    generation = time.process_time() - c
    phases: dict[str, float] = {}

    def phase(name: str, fn: Callable[[], Any]) -> Any:
        c = time.process_time()
        out = fn()
        phases[name] = round(time.process_time() - c, 3)
        return out

    fit_wall, fit_cpu = time.perf_counter(), time.process_time()
    ev = phase("evaluator", lambda: PolicyEvaluator.from_mdp(mdp))
    ds = phase(
        "labels", lambda: make_synthetic_dataset(mdp, 1000, np.random.default_rng(0), label_model="regret")
    )
    learner = phase("policy set + SF", lambda: RegretLearner(mdp, n_policies=20))
    phase("training", lambda: learner.learn(ds))
    score = phase("score", lambda: ev.scaled_return(learner.policy()))
    return {"fit_wall_s": time.perf_counter() - fit_wall, "fit_cpu_s": time.process_time() - fit_cpu,
            "fit_cpu_by_phase": phases, "board_generation_cpu_s": round(generation, 3),
            "n_states": mdp.n_states, "scaled_return": score, "n_policies": len(learner.policy_set)}  # fmt: skip


MILLION_ROWS: dict[str, tuple[str, dict[str, Any]]] = {
    "pr_qn": ("1M P_Σr (quasi-Newton)", {"optimizer": "quasi_newton", "n_steps": 200}),
    "sf_qn": ("1M SF regret (quasi-Newton)", {"optimizer": "quasi_newton", "n_steps": 200}),
    "exact": ("1M exact regret (Adam, 500 steps)", {}),
    "exact_2t": ("1M exact regret (Adam, 500, 2 threads)", {"num_threads": 2}),
    "exact_qn": ("1M exact regret (quasi-Newton)", {"optimizer": "quasi_newton", "n_steps": 200}),
    "exact_none": ("1M exact regret (Adam, no warm start)", {"warm_start": "none"}),
}


def million_row(key: str) -> dict[str, Any]:
    """One 1M-pair fit in this (fresh) process: the dataset, then ``learn()`` timed, its peak RSS."""
    mdp = load_reference_mdp(MDP_100).compile()
    ds = make_synthetic_dataset(
        mdp, 1_000_000, np.random.default_rng(0), label_model="regret", noise="stochastic"
    )
    ev = PolicyEvaluator.from_mdp(mdp)
    before = peak_mb()
    kwargs = MILLION_ROWS[key][1]
    cls = {"pr": PartialReturnLearner, "sf": RegretLearner}.get(key[:2], ExactRegretLearner)
    learner = cls(mdp, **kwargs)
    t, c = time.perf_counter(), time.process_time()
    learner.learn(ds)
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    return {"wall_s": wall, "cpu_s": cpu, "peak_mb": peak_mb(), "peak_after_dataset_mb": before,
            "loss": learner.final_loss_, "steps": learner.n_steps_done_,
            "scaled_return": ev.scaled_return(learner.policy())}  # fmt: skip


def million(keys: list[str]) -> list[tuple[str, dict[str, Any]]]:
    """1M stochastic regret labels on MDP_100, each fit in its own process (so each peak RSS is its own:
    interpreter + torch ≈ 280 MB, the dataset and its labelling, the fit)."""
    rows = []
    for key in keys:
        out = subprocess.run([sys.executable, __file__, "--million-row", key], check=True,
                             capture_output=True, text=True).stdout  # fmt: skip
        rows.append((MILLION_ROWS[key][0], json.loads(out.strip().splitlines()[-1])))
    return rows


def run_reference(reference: Path, commands: list[str]) -> dict[str, float]:
    """Wall and CPU seconds of the reference's processes minus one start-up + import each."""
    scratch = Path(tempfile.mkdtemp(prefix="ref-oa-"))
    try:
        (scratch / "data" / "results" / "scaled").mkdir(parents=True)
        (scratch / "data" / "input").symlink_to(reference / "data" / "input")
        np.save(scratch / "succ_feats_no_gt.npy", np.zeros(1))  # REFERENCE pitfall 7: dummies in the CWD
        np.save(scratch / "pis_no_gt.npy", np.zeros(1))
        env = {**os.environ, "PYTHONPATH": str(reference), "MPLBACKEND": "Agg"}

        def run(cmd: str) -> tuple[float, float]:
            before = os.times()
            t = time.perf_counter()
            subprocess.run(f"{sys.executable} {cmd}", shell=True, cwd=scratch, env=env, check=True,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
            after = os.times()
            return time.perf_counter() - t, (after.children_user - before.children_user) + (
                after.children_system - before.children_system
            )

        start_wall, start_cpu = run(REF_IMPORT)
        wall = cpu = 0.0
        for cmd in commands:
            w, c = run(cmd)
            wall, cpu = wall + w - start_wall, cpu + c - start_cpu
        return {"wall_s": wall, "cpu_s": cpu, "startup_wall_s": start_wall, "startup_cpu_s": start_cpu}
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def fmt(row: dict[str, Any]) -> str:
    extra = {k: v for k, v in row.items() if k not in ("wall_s", "cpu_s", "peak_mb")}
    return (
        f"wall {row['wall_s']:7.3f} s  CPU {row['cpu_s']:7.3f} s  peak {row['peak_mb']:6.0f} MB  "
        + json.dumps(extra, default=str)
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--only", nargs="+", default=["u1", "u3", "board30", "board100", "million"],
                        choices=["u1", "u3", "board30", "board100", "million"])  # fmt: skip
    parser.add_argument("--reference", type=Path, default=None, help="a checkout of the authors' OA code")
    parser.add_argument("--rounds", type=int, default=1, help="alternations ours / reference per unit")
    parser.add_argument("--board", type=int, default=100, help="side of the large board (board100)")
    parser.add_argument("--million-rows", nargs="+", default=list(MILLION_ROWS), choices=list(MILLION_ROWS))
    parser.add_argument("--million-row", default=None, choices=list(MILLION_ROWS), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.million_row is not None:  # a child of the million unit: one fit, one JSON line
        print(json.dumps(million_row(args.million_row)))
        return 0
    BIG_BOARD[0] = args.board
    print(f"uptime: {os.popen('uptime').read().strip()}")
    units: dict[str, Callable[[], dict[str, Any]]] = {
        "u1": u1,
        "u3": u3,
        "board30": board30,
        "board100": board100,
    }
    for name in args.only:
        if name == "million":
            for label, row in million(args.million_rows):
                print(f"{label:40s} {fmt(row)}", flush=True)
            continue
        timed(units[name]) if name in ("u1", "u3") else None  # warm-up: first-call imports and caches
        ours: list[dict[str, Any]] = []
        theirs: list[dict[str, float]] = []
        for _ in range(args.rounds):
            ours.append(timed(units[name]))
            print(f"{name:8s} ours  {fmt(ours[-1])}", flush=True)
            if args.reference is not None and name in ("u1", "u3"):
                theirs.append(run_reference(args.reference, REF_U1 if name == "u1" else REF_U3))
                print(f"{name:8s} reference wall {theirs[-1]['wall_s']:8.2f} s  CPU {theirs[-1]['cpu_s']:8.2f} s "
                      f"(start-up {theirs[-1]['startup_wall_s']:.2f} s wall subtracted per process)", flush=True)  # fmt: skip
        if theirs:
            ow, oc = np.median([o["wall_s"] for o in ours]), np.median([o["cpu_s"] for o in ours])
            tw, tc = np.median([t["wall_s"] for t in theirs]), np.median([t["cpu_s"] for t in theirs])
            print(f"{name:8s} measured ratio reference / ours: ×{tw / ow:.0f} wall, ×{tc / oc:.0f} CPU "
                  f"(medians of {args.rounds} alternating rounds)")  # fmt: skip
        elif name in RECORDED:
            rec = RECORDED[name]
            print(f"{name:8s} recorded reference (not measured here): train {rec['train']} s, "
                  f"process total {rec['total']} s — {rec['note']}")  # fmt: skip
    print(f"uptime: {os.popen('uptime').read().strip()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
