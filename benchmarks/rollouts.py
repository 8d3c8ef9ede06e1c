#!/usr/bin/env python
"""Time the random-board generator at large sizes and the rollout pipeline on the delivery domain.

    python benchmarks/rollouts.py            # sizes 30×30 and 100×100, 10 seeds each
    python benchmarks/rollouts.py --seeds 20

Units (median and max wall time over seeds; the machine load is printed first):

* ``generate``: :func:`delivery_env.generate_random_board` with ``shape=(n, n)`` (draws until the goal is
  reachable from every start cell; ``redraws`` is how many layouts were rejected);
* ``env``: building ``RandomDelivery-v0`` on that board (compiling the MDP);
* ``A* (VI)``: :meth:`rlhf.teachers.TabularAdvantageOracle.from_mdp` (value iteration on the sparse
  transition matrix);
* ``rollout``: :func:`rlhf.rollouts.collect_trajectories` of the random policy, steps per second, per
  observation mode, and :func:`rlhf.rollouts.fragment` of 10,000 segments.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import gymnasium as gym
import numpy as np

import delivery_env
from rlhf.rollouts import collect_trajectories, fragment
from rlhf.teachers import TabularAdvantageOracle


def timed(fn):  # type: ignore[no-untyped-def]
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--sizes", type=int, nargs="+", default=[30, 100])
    args = parser.parse_args()
    print(f"load average: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"{'size':>8} {'unit':>10} {'median s':>9} {'max s':>7}  note")
    for n in args.sizes:
        gen, env_t, vi_t, redraws = [], [], [], []
        for seed in range(args.seeds):
            rb, t = timed(lambda: delivery_env.generate_random_board(seed, shape=(n, n)))  # noqa: B023
            gen.append(t)
            redraws.append(rb.n_redraws)
            env, t = timed(lambda: delivery_env.make_random_delivery_env(seed, shape=(n, n)))  # noqa: B023
            env_t.append(t)
            if seed < 3:
                _, t = timed(lambda: TabularAdvantageOracle.from_mdp(env))  # noqa: B023
                vi_t.append(t)
        for name, ts, note in (
            ("generate", gen, f"redraws median {int(np.median(redraws))}, max {max(redraws)}"),
            ("env", env_t, ""),
            ("A* (VI)", vi_t, "3 seeds"),
        ):
            print(f"{n:>4}x{n:<3} {name:>10} {statistics.median(ts):9.3f} {max(ts):7.3f}  {note}")
    for mode in ("index", "coordinates", "local_image", "board_image"):
        env = gym.make("delivery_env/Delivery-v0", observation=mode)
        trajs, t = timed(lambda: collect_trajectories(env, None, 20_000, np.random.default_rng(0)))  # noqa: B023
        _, tf = timed(lambda: fragment(trajs, 10_000, np.random.default_rng(1)))  # noqa: B023
        print(f"rollout {mode:>12}: {20_000 / t:8.0f} steps/s; fragment 10,000 segments {tf:.3f} s")


if __name__ == "__main__":
    main()
