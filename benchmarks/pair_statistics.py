#!/usr/bin/env python
"""Small units on the pair statistics against another checkout, alternating (issue 12).

    python benchmarks/pair_statistics.py --baseline /path/to/other/checkout --rounds 2

Each round runs, in a fresh process per checkout (this one, then the baseline), ``learn()`` of U1
(Â*, 1000 pairs, LR 2, 1000 steps), U3 (tabular SF regret, 1000 pairs, 800 steps), U4 (the same, 10,000
pairs, 500 steps), P_Σr with 6 features (1000 pairs) and the exact regret learner (1000 pairs, 500
steps) on MDP_100 with noiseless regret labels, and prints each unit's CPU time (``time.process_time``,
min of 3) and the load.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MDP_100 = ROOT.parent / "shared" / "data" / "reference_mdps" / "MDP_100.json"


def units() -> dict[str, float]:
    import numpy as np

    from delivery_env import load_reference_mdp
    from rlhf.labelers import make_synthetic_dataset
    from rlhf.learners import AdvantageLearner, ExactRegretLearner, PartialReturnLearner, RegretLearner

    mdp = load_reference_mdp(MDP_100).compile()
    ds = make_synthetic_dataset(mdp, 1000, np.random.default_rng(0), label_model="regret", noise="noiseless")
    ds10 = make_synthetic_dataset(
        mdp, 10000, np.random.default_rng(0), label_model="regret", noise="noiseless"
    )
    AdvantageLearner(mdp, learning_rate=2.0, n_steps=50).learn(ds)  # warm-up: first-call imports
    pset = RegretLearner(mdp, features="tabular", n_steps=1).policy_set
    rows = {
        "U1": (lambda: AdvantageLearner(mdp, learning_rate=2.0, n_steps=1000), ds),
        "U3": (lambda: RegretLearner(mdp, features="tabular", n_steps=800, policy_set=pset), ds),
        "U4": (lambda: RegretLearner(mdp, features="tabular", n_steps=500, policy_set=pset), ds10),
        "P_Σr 6 features": (lambda: PartialReturnLearner(mdp, n_steps=1000), ds),
        "exact 1k": (lambda: ExactRegretLearner(mdp), ds),
    }
    out = {}
    for name, (make, data) in rows.items():
        best = float("inf")
        for _ in range(3):
            learner = make()
            c = time.process_time()
            learner.learn(data)
            best = min(best, time.process_time() - c)
        out[name] = best
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--baseline", type=Path, required=True, help="another checkout of this repository")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--child", type=Path, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child is not None:  # one checkout's units, one JSON line
        sys.path.insert(0, str(args.child))
        print(json.dumps(units()))
        return 0
    for r in range(args.rounds):
        for label, tree in (("this", ROOT), ("baseline", args.baseline.resolve())):
            env = {**os.environ, "PYTHONPATH": str(tree)}
            out = subprocess.run([sys.executable, __file__, "--baseline", str(tree), "--child", str(tree)],
                                 check=True, capture_output=True, text=True, env=env).stdout  # fmt: skip
            times = json.loads(out.strip().splitlines()[-1])
            print(f"round {r + 1} {label:8s} " + "  ".join(f"{k} {v:.3f} s" for k, v in times.items()),
                  f"| {os.popen('uptime').read().strip()}", flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
