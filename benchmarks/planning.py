#!/usr/bin/env python
"""Time exact planning and evaluation against the reference's timings (REFERENCE B3).

    python benchmarks/planning.py                 # delivery task, MDP_100 (if ../shared/data), 100×100 board
    python benchmarks/planning.py --repeats 50 --size 200

Units (γ = 0.999 as in the reference's evaluation):

* ``VI``: :func:`rlhf.planning.value_iteration` (to 1e-10, finished exactly by policy iteration);
  the reference's ``value_iteration`` stops at THETA = 0.001.
* ``VI + π* + eval π*``: what the reference's ``get_gt_avg_return`` does.
* ``eval uniform``: exact evaluation of the uniform random policy (the reference iterates to THETA).
* ``PolicyEvaluator``: everything a scaled return needs: VI, max-ent π*, evaluation of π* and of the
  uniform policy.

Each unit is run ``--repeats`` times on the compiled MDP's sparse ``(S·A, S)`` transition matrix and the
median wall time is printed, with the ratio reference / ours where the reference was measured.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from delivery_env import compile_board, delivery_task, generate_random_board, load_reference_mdp  # noqa: E402
from delivery_env.mdp import DeliveryMDP  # noqa: E402
from rlhf.evaluation import PolicyEvaluator  # noqa: E402
from rlhf.planning import (  # noqa: E402
    max_entropy_optimal_policy,
    policy_evaluation,
    uniform_random_policy,
    value_iteration,
)

GAMMA = 0.999
REFERENCE_MDP_100 = ROOT / ".." / "shared" / "data" / "reference_mdps" / "MDP_100.json"

# REFERENCE B3 (the authors' code run alone on a 2-core Xeon, torch 2.13 CPU, 2026-12), seconds. These are
# *recorded*, not measured in this run: the "rec / ours" column divides by constants from another day and
# machine load. Measured side-by-side ratios: benchmarks/end_to_end.py --reference PATH.
RECORDED_ON = "REFERENCE B3, recorded 2026-12, 2-core Xeon, alone"
REFERENCE_TIMES: dict[str, dict[str, float]] = {
    "delivery 10×10": {"VI": 0.023, "VI + π* + eval π*": 0.044, "eval π*": 0.058, "eval uniform": 0.34},
    "MDP_100 10×5": {"VI": 0.010, "VI + π* + eval π*": 0.020, "eval π*": 0.009, "eval uniform": 0.81},
}


def median_time(fn: Callable[[], object], repeats: int) -> float:
    fn()  # warm-up (caches, imports)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def units(mdp: DeliveryMDP) -> dict[str, Callable[[], object]]:
    p, r, term, d0 = mdp.transition_sparse, mdp.reward_matrix, mdp.terminal_mask, mdp.initial_state_dist
    uniform = uniform_random_policy(mdp.n_states, mdp.n_actions)
    pi_star = max_entropy_optimal_policy(value_iteration(p, r, term, GAMMA).q_values)

    def gt_avg_return() -> float:
        res = value_iteration(p, r, term, GAMMA)
        pi = max_entropy_optimal_policy(res.q_values)
        return float(d0 @ policy_evaluation(p, r, pi, term, GAMMA))

    return {
        "VI": lambda: value_iteration(p, r, term, GAMMA),
        "VI + π* + eval π*": gt_avg_return,
        "eval π*": lambda: policy_evaluation(p, r, pi_star, term, GAMMA),
        "eval uniform": lambda: policy_evaluation(p, r, uniform, term, GAMMA),
        "PolicyEvaluator": lambda: PolicyEvaluator(p, r, term, d0, GAMMA),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=20, help="timed runs per unit (median reported)")
    parser.add_argument("--size", type=int, default=100, help="side of the large random board")
    parser.add_argument("--board-seed", type=int, default=0, help="seed of the large random board")
    args = parser.parse_args(argv)

    cases: list[tuple[str, Callable[[], DeliveryMDP]]] = [
        ("delivery 10×10", lambda: compile_board(delivery_task()))
    ]
    if REFERENCE_MDP_100.is_file():
        cases.append(("MDP_100 10×5", lambda: load_reference_mdp(REFERENCE_MDP_100).compile()))
    else:
        print(f"(skipping MDP_100: {REFERENCE_MDP_100.resolve()} not found)")
    n = args.size
    cases.append((f"random {n}×{n}", lambda: generate_random_board(args.board_seed, shape=(n, n)).compile()))

    print(f"numpy {np.__version__}; γ = {GAMMA}; median of {args.repeats} runs")
    print(f"reference column: {RECORDED_ON} (recorded, not run here)")
    header = f"{'MDP':<16} {'unit':<20} {'ours (s)':>10} {'rec. ref (s)':>14} {'rec / ours':>11}"
    print(header)
    print("-" * len(header))
    for name, build in cases:
        t0 = time.perf_counter()
        mdp = build()
        _ = mdp.transition_sparse, mdp.reward_matrix
        t_build = time.perf_counter() - t0
        ev = PolicyEvaluator.from_mdp(mdp, gamma=GAMMA)
        print(f"{name:<16} {'board + compile':<20} {t_build:>10.4f} {'':>14} {'':>11}")
        repeats = args.repeats if mdp.n_states <= 1000 else max(3, args.repeats // 4)
        for unit, fn in units(mdp).items():
            t = median_time(fn, repeats)
            ref = REFERENCE_TIMES.get(name, {}).get(unit)
            ref_s = f"{ref:>14.3f}" if ref is not None else f"{'–':>14}"
            ratio = f"{ref / t:>10.0f}×" if ref is not None else f"{'':>11}"
            print(f"{name:<16} {unit:<20} {t:>10.4f} {ref_s} {ratio}")
        print(
            f"{name:<16} J(π*) = {ev.optimal_return:.3f}, J(uniform) = {ev.random_return:.3f}, "
            f"S = {mdp.n_states}, converged = {ev.optimal.converged}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
