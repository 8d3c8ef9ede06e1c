#!/usr/bin/env python
"""The cost of a first-order training step of the low-dimensional learners (issue 12): the host
(NumPy) step, ``gradient="auto"``, against the same hand-derived step as torch ops, ``gradient="analytic"``,
run alternately in one process, one torch thread.

    python benchmarks/steps.py                                  # U1, U3 and sweep cells, 3 rounds
    python benchmarks/steps.py --only u3 --rounds 5
    python benchmarks/steps.py --only sweep --sizes 300 100000 --boards 0 1 2

Units (noiseless regret labels, γ = 0.999, each learner's defaults unless stated):

* ``u1``: MDP_100, 1000 labels, P_Σr → Â* (tabular, LR 2, 1000 full-batch steps);
* ``u3``: MDP_100, 1000 labels, P_regret with a tabular r̂ over a generated Π (800 full-batch steps);
* ``sweep``: Fig.-7 cells — generated boards (``generate_random_board(seed)``, the sweep's MDPs), P_Σr
  with 6 linear features (1000 steps) and successor-feature regret (Π of ≤ 100 policies, 500 steps)
  at each size.

Each row: ``learn()`` CPU seconds (``time.process_time``; median over the rounds) for both paths, that
divided by the steps (``ms/step``: the statistics' construction included, e.g. ≈ 0.1 s of the P_Σr fit at
100k pairs), the ratio, and both final losses (equal to round-off, except where Eq. 7's
low-temperature softmax amplifies round-off over hundreds of steps: docs/models.md).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from delivery_env import generate_random_board, load_reference_mdp  # noqa: E402
from rlhf.labelers import make_synthetic_dataset  # noqa: E402
from rlhf.learners import AdvantageLearner, PartialReturnLearner, PreferenceLearner, RegretLearner  # noqa: E402
from rlhf.successor_features import generate_policy_set  # noqa: E402

MDP_100 = ROOT.parent / "shared" / "data" / "reference_mdps" / "MDP_100.json"
Make = Callable[[str], PreferenceLearner[Any]]


def units(only: list[str], sizes: list[int], boards: list[int]) -> list[tuple[str, Make, Any]]:
    out: list[tuple[str, Make, Any]] = []
    if {"u1", "u3"} & set(only):
        mdp = load_reference_mdp(MDP_100).compile()
        ds = make_synthetic_dataset(mdp, 1000, np.random.default_rng(0), label_model="regret")
        if "u1" in only:
            out.append(("u1 P_Σr → Â*, 1000 steps", lambda g: AdvantageLearner(mdp, learning_rate=2.0, n_steps=1000, gradient=g), ds))  # fmt: skip
        if "u3" in only:
            probe = RegretLearner(mdp, features="tabular", n_steps=800)
            pset = probe.policy_set
            out.append(("u3 P_regret tabular, 800 steps", lambda g: RegretLearner(mdp, features="tabular", n_steps=800, policy_set=pset, gradient=g), ds))  # fmt: skip
    if "sweep" in only:
        for seed in boards:
            mdp = generate_random_board(seed).compile()
            pset = generate_policy_set(mdp.transition_matrix, mdp.expected_features, mdp.terminal_mask,
                                       mdp.reward_weights, np.random.default_rng(seed))  # fmt: skip
            for n in sizes:
                ds = make_synthetic_dataset(mdp, n, np.random.default_rng(n), label_model="regret")
                out.append((f"board {seed} N={n} P_Σr 6 features", lambda g, m=mdp: PartialReturnLearner(m, gradient=g), ds))  # fmt: skip
                out.append((f"board {seed} N={n} SF regret ({len(pset)} policies)", lambda g, m=mdp, p=pset: RegretLearner(m, policy_set=p, gradient=g), ds))  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", nargs="+", default=["u1", "u3", "sweep"], choices=["u1", "u3", "sweep"])
    p.add_argument("--sizes", type=int, nargs="+", default=[300, 3000, 30000, 100000])
    p.add_argument("--boards", type=int, nargs="+", default=[0, 1])
    p.add_argument("--rounds", type=int, default=3)
    args = p.parse_args(argv)
    print(f"uptime: {os.popen('uptime').read().strip()}")
    for name, make, ds in units(args.only, args.sizes, args.boards):
        cpu: dict[str, list[float]] = {"analytic": [], "auto": []}
        loss: dict[str, float] = {}
        steps = 0
        for _ in range(args.rounds):
            for gradient in ("analytic", "auto"):  # alternating
                learner = make(gradient)
                c = time.process_time()
                learner.learn(ds)
                cpu[gradient].append(time.process_time() - c)
                loss[gradient] = float(learner.final_loss_ or np.nan)
                steps = learner.n_steps_done_
        t_torch, t_host = statistics.median(cpu["analytic"]), statistics.median(cpu["auto"])
        print(f"{name:42s} learn() CPU: torch ops {t_torch:7.3f} s ({1e3 * t_torch / steps:6.3f} ms/step)  "
              f"host {t_host:7.3f} s ({1e3 * t_host / steps:6.3f} ms/step)  ×{t_torch / t_host:4.1f}  "
              f"final loss {loss['analytic']:.10f} / {loss['auto']:.10f}", flush=True)  # fmt: skip
    print(f"uptime: {os.popen('uptime').read().strip()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
