#!/usr/bin/env python
"""Time the policy set Π (``rlhf.successor_features.generate_policy_set``) on four MDPs, optionally
alternating with another checkout of the code (for a measured ratio, same session).

    python benchmarks/policy_sets.py
    python benchmarks/policy_sets.py --baseline /path/to/old/checkout --rounds 2

MDP_100 with U3's rule (≤ 100 policies, stop after 100 duplicates), a 10×10 random board (a sweep MDP),
a 30×30 board and a 100×100 board (20 policies). Each prints the minimum CPU time (``time.process_time``)
of 3 runs (1 at 100×100), the number of policies, wall time and peak RSS. With ``--baseline`` the same
script runs under ``PYTHONPATH=<baseline>`` in a subprocess, alternating with this checkout.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MDP_100 = ROOT.parent / "shared" / "data" / "reference_mdps" / "MDP_100.json"


def measure() -> dict[str, object]:
    import numpy as np

    from delivery_env import generate_random_board, load_reference_mdp
    from rlhf.arrays import compact_transition
    from rlhf.successor_features import generate_policy_set

    cases = [
        ("MDP_100 (U3 rule)", load_reference_mdp(MDP_100).compile(), 100, 3),
        ("10x10 board seed 0", generate_random_board(0).compile(), 100, 3),
        ("30x30 board", generate_random_board(0, shape=(30, 30)).compile(), 100, 3),
        ("100x100 board, 20 policies", generate_random_board(0, shape=(100, 100)).compile(), 20, 1),
    ]
    out: dict[str, object] = {}
    for name, mdp, n, reps in cases:
        p = compact_transition(mdp.transition_sparse, mdp.n_states, mdp.n_actions)
        cpu, wall = [], []
        for _ in range(reps):
            c, w = time.process_time(), time.perf_counter()
            ps = generate_policy_set(
                p,
                mdp.expected_features,
                mdp.terminal_mask,
                mdp.reward_weights,
                np.random.default_rng(0),
                n_policies=n,
            )
            cpu.append(time.process_time() - c)
            wall.append(time.perf_counter() - w)
        out[name] = {"cpu_s": round(min(cpu), 3), "wall_s": round(min(wall), 3), "n_policies": len(ps)}
    out["peak_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--baseline", type=Path, default=None, help="another checkout, run alternating")
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--json", action="store_true", help=argparse.SUPPRESS)  # one measurement, as JSON
    args = parser.parse_args()
    if args.json:
        print(json.dumps(measure()))
        return 0
    print(f"uptime: {os.popen('uptime').read().strip()}")
    for _ in range(args.rounds):
        sides = [("this checkout", str(ROOT))] + ([("baseline", str(args.baseline))] if args.baseline else [])
        for label, path in sides:
            env = {**os.environ, "PYTHONPATH": path}
            res = subprocess.run([sys.executable, __file__, "--json"], env=env, cwd="/", capture_output=True,
                                 text=True, check=True)  # fmt: skip
            print(f"{label:14s} {res.stdout.strip()}", flush=True)
    print(f"uptime: {os.popen('uptime').read().strip()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
