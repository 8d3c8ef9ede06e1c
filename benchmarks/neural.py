#!/usr/bin/env python
"""Measure the neural learners of issue 10 (not timed tests; results go to docs/neural.md).

    python benchmarks/neural.py delivery      # delivery task, coordinates, 10,000 noiseless regret pairs, 5 seeds
    python benchmarks/neural.py board         # a 30×30 random board, ≤ 30,000 pairs
    python benchmarks/neural.py throughput    # pair-epochs/s of a 2×64 MLP (+ peak memory)

``delivery`` and ``board``: per seed, pairs from rollouts of the random policy (same-start), labelled by
the exact-A* regret teacher, then the neural greedy Â* (coordinates, optional Fourier features) and,
on the same pairs, the tabular :class:`rlhf.learners.AdvantageLearner` (a free (S, A) table) — both
evaluated exactly (scaled return, SPEC §5). The classic-control table comes from
``python train.py neural --env ID --seeds 0 1 2 ...`` (see docs/neural.md). Prints one JSON line per
measurement, with the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import time
from typing import Any

import gymnasium as gym
import numpy as np

import delivery_env  # noqa: F401  (registers the envs)
from rlhf.evaluation import PolicyEvaluator
from rlhf.learners import AdvantageLearner
from rlhf.learners.neural import NeuralAdvantageLearner, NeuralRegretLearner, NeuralRewardLearner
from rlhf.rollouts import collect_pairs, projected_scaled_return
from rlhf.teachers import RegretTeacher, TabularAdvantageOracle, label_pairs


def _emit(record: dict[str, Any]) -> None:
    record["load_average"] = [round(x, 2) for x in os.getloadavg()]
    print(json.dumps(record), flush=True)


def exact_comparison(env: gym.Env, n_pairs: int, seed: int, **learner: Any) -> dict[str, Any]:
    base = env.unwrapped
    oracle = TabularAdvantageOracle.from_mdp(base)
    first, second = collect_pairs(env, None, n_pairs, np.random.default_rng(seed))
    prefs = label_pairs(first, second, RegretTeacher(oracle=oracle))
    start = time.perf_counter()
    neural = NeuralAdvantageLearner(
        env.observation_space, env.action_space, seed=seed, device="cpu", **learner
    )
    neural.learn(prefs)
    neural_s = time.perf_counter() - start
    evaluator = PolicyEvaluator.from_mdp(base.mdp)
    start = time.perf_counter()
    tabular = AdvantageLearner(base.mdp, seed=seed, device="cpu").learn(prefs.to_preference_dataset())
    tabular_s = time.perf_counter() - start
    return {
        "seed": seed,
        "n_pairs": len(prefs),
        "neural_greedy_advantage": round(
            projected_scaled_return(neural.greedy_policy(), env, evaluator=evaluator), 4
        ),
        "tabular_greedy_advantage": round(float(evaluator.scaled_return(tabular.greedy_policy())), 4),
        "neural_epochs": neural.epochs_done_,
        "neural_seconds": round(neural_s, 1),
        "tabular_seconds": round(tabular_s, 1),
        "neural_val_loss": neural.best_val_loss_,
    }


def throughput(n_pairs: int, epochs: int, batch_sizes: list[int], threads_list: list[int]) -> dict[str, Any]:
    """Pair-epochs/s of the partial-return and regret learners (2×64 MLPs, L = 3, no held-out split)."""
    env = gym.make("delivery_env/Delivery-v0", observation="coordinates")
    first, second = collect_pairs(env, None, n_pairs, np.random.default_rng(0), pairing="random")
    prefs = label_pairs(first, second, RegretTeacher(oracle=TabularAdvantageOracle.from_mdp(env.unwrapped)))
    out: dict[str, Any] = {"n_pairs": len(prefs), "epochs": epochs, "hidden": [64, 64]}
    for cls in (NeuralRewardLearner, NeuralRegretLearner):
        for batch_size in batch_sizes:
            for threads in threads_list:
                learner = cls(
                    env.observation_space,
                    env.action_space,
                    hidden_sizes=(64, 64),
                    batch_size=batch_size,
                    n_epochs=epochs,
                    validation_fraction=0.0,
                    num_threads=threads,
                    device="cpu",
                )
                cpu = time.process_time()
                learner.learn(prefs)
                cpu = time.process_time() - cpu
                key = f"{cls.__name__}_batch{batch_size}_threads{threads}"
                out[key] = round(learner.pair_epochs_per_second_)  # per wall second
                out[key + "_per_cpu_s"] = round(len(prefs) * learner.epochs_done_ / cpu)
    out["peak_rss_mib"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", choices=["delivery", "board", "throughput"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--pairs", type=int, default=None)
    parser.add_argument("--fourier", type=int, default=None)
    parser.add_argument("--hidden", type=int, nargs="+", default=[64, 64])
    parser.add_argument("--lr", type=float, default=3e-3)
    parser.add_argument("--epochs", type=int, default=300)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args()
    if args.what == "throughput":
        _emit({"what": "throughput", **throughput(args.pairs or 20_000, 5, [256, 4096], args.threads)})
        return
    if args.what == "delivery":
        env = gym.make("delivery_env/Delivery-v0", observation="coordinates")
        pairs, fourier = args.pairs or 10_000, 8 if args.fourier is None else args.fourier
    else:
        env = gym.make(
            "delivery_env/RandomDelivery-v0", board_seed=0, shape=(30, 30), observation="coordinates"
        )
        pairs, fourier = args.pairs or 30_000, 24 if args.fourier is None else args.fourier
    learner = {
        "fourier_features": fourier,
        "hidden_sizes": tuple(args.hidden),
        "learning_rate": args.lr,
        "n_epochs": args.epochs,
        "patience": 20,
        "batch_size": args.batch_size,
    }
    for seed in args.seeds:
        record = exact_comparison(env, pairs, seed, **learner)
        _emit(
            {
                "what": args.what,
                **{k: list(v) if isinstance(v, tuple) else v for k, v in learner.items()},
                **record,
            }
        )


if __name__ == "__main__":
    main()
