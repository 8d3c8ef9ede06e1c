#!/usr/bin/env python
"""Measure the neural learners of issue 10 (not timed tests; results go to docs/neural.md).

    python benchmarks/neural.py delivery      # delivery task, coordinates, 10,000 noiseless regret pairs, 5 seeds
    python benchmarks/neural.py board         # a 30×30 random board, ≤ 30,000 pairs
    python benchmarks/neural.py throughput    # pair-epochs/s of a 2×64 MLP (+ peak memory)
    python benchmarks/neural.py throughput --imitation /work/venv-imitation/bin/python --threads 1 2
        # ... and imitation's reward trainer on the same pairs, alternately, with the ratio

``delivery`` and ``board``: per seed, pairs from rollouts of the random policy (same-start), labelled by
the exact-A* regret teacher, then the neural greedy Â* (coordinates, optional Fourier features) and,
on the same pairs, the tabular :class:`rlhf.learners.AdvantageLearner` (a free (S, A) table) — both
evaluated exactly (scaled return, SPEC §5). The classic-control table comes from
``python train.py neural --env ID --seeds 0 1 2 ...`` (see docs/neural.md). Prints one JSON line per
measurement, with the load average.

``throughput``: ``--pairs`` (default 4,000) delivery pairs (L = 3, random pairing, coordinates without
Fourier features), 5 epochs per timed ``learn`` of :class:`NeuralRewardLearner` and
:class:`NeuralRegretLearner` (no held-out split) for every ``--batch-sizes`` × ``--threads``; with
``--imitation PY``, ``benchmarks/peers/imitation_throughput.py --serve`` runs in that python (imitation's
venv) and times ``BasicRewardTrainer`` (``--imitation-epochs`` epochs, ``BasicRewardNet`` with the same
``--hidden`` sizes, the same batch size and torch threads) on the same pairs, written to a temporary
``.npz``. Each round times every configuration, ours and imitation's in turn, the order reversed every
other round; medians over ``--rounds``; pair-epochs per wall second and per CPU second of the timing
process; ``ratio_*`` = ours (partial return, the same task as imitation's trainer) / imitation's.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import tempfile
import time
from pathlib import Path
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


def _pairs_for_throughput(n_pairs: int) -> Any:
    env = gym.make("delivery_env/Delivery-v0", observation="coordinates")
    first, second = collect_pairs(env, None, n_pairs, np.random.default_rng(0), pairing="random")
    prefs = label_pairs(first, second, RegretTeacher(oracle=TabularAdvantageOracle.from_mdp(env.unwrapped)))
    return env, prefs


def _time_ours(
    cls: type, env: gym.Env, prefs: Any, hidden: tuple[int, ...], batch: int, threads: int, epochs: int
) -> tuple[float, float]:
    """``(wall, CPU)`` seconds of one ``learn`` (``epochs`` epochs, no held-out split)."""
    learner = cls(
        env.observation_space,
        env.action_space,
        hidden_sizes=hidden,
        batch_size=batch,
        n_epochs=epochs,
        validation_fraction=0.0,
        num_threads=threads,
        device="cpu",
    )
    wall, cpu = time.perf_counter(), time.process_time()
    learner.learn(prefs)
    return time.perf_counter() - wall, time.process_time() - cpu


class ImitationPeer:
    """imitation's ``BasicRewardTrainer`` in its own venv: ``benchmarks/peers/imitation_throughput.py
    --serve`` as a subprocess, timing requests on the pairs written to ``folder``."""

    def __init__(self, python: str, prefs: Any, n_actions: int, folder: Path) -> None:
        path = folder / "pairs.npz"
        np.savez(
            path,
            first_obs=np.asarray(prefs.first.observations, np.float32),
            first_acts=np.asarray(prefs.first.actions, np.int64),
            second_obs=np.asarray(prefs.second.observations, np.float32),
            second_acts=np.asarray(prefs.second.actions, np.int64),
            labels=np.asarray(prefs.labels, np.float32),
            n_actions=np.array(n_actions),
        )
        script = Path(__file__).parent / "peers" / "imitation_throughput.py"
        self.proc = subprocess.Popen(
            [python, str(script), "--serve", str(path)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        self.ready = self._reply()

    def _reply(self) -> dict[str, Any]:
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line:
            raise SystemExit(f"imitation peer ended (exit {self.proc.wait()}); see its stderr above")
        return dict(json.loads(line))

    def time(self, hidden: tuple[int, ...], batch: int, threads: int, epochs: int) -> dict[str, Any]:
        assert self.proc.stdin is not None
        request = {"hidden": list(hidden), "batch_size": batch, "threads": threads, "epochs": epochs}
        self.proc.stdin.write(json.dumps(request) + "\n")
        self.proc.stdin.flush()
        return self._reply()

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write("\n")
        self.proc.stdin.close()
        self.proc.wait(timeout=60)


def throughput(
    n_pairs: int,
    epochs: int,
    batch_sizes: list[int],
    threads_list: list[int],
    *,
    imitation: str | None = None,
    imitation_epochs: int = 1,
    rounds: int = 3,
    hidden: tuple[int, ...] = (64, 64),
) -> dict[str, Any]:
    """Pair-epochs/s of the partial-return and regret learners (MLPs of ``hidden``, L = 3, no held-out
    split) and, with ``imitation`` (the python of imitation's venv), of imitation's reward trainer on
    the same pairs with the same hidden sizes and batch, timed alternately with ours in ``rounds``
    rounds (the order reversed every other round); medians per configuration, and the ratio."""
    env, prefs = _pairs_for_throughput(n_pairs)
    n = len(prefs)
    out: dict[str, Any] = {"n_pairs": n, "epochs": epochs, "hidden": list(hidden), "rounds": rounds}
    out["load_before"] = [round(x, 2) for x in os.getloadavg()]
    tmp = tempfile.TemporaryDirectory(prefix="neural-throughput-")
    peer = None
    if imitation is not None:
        peer = ImitationPeer(imitation, prefs, int(env.action_space.n), Path(tmp.name))
        out["imitation"] = peer.ready
        out["imitation_epochs"] = imitation_epochs
    configs = [(b, t) for b in batch_sizes for t in threads_list]
    classes = {"partial_return": NeuralRewardLearner, "regret": NeuralRegretLearner}
    for cls in classes.values():  # warm-up, untimed (lazy imports, first-call costs)
        _time_ours(cls, env, prefs, hidden, batch_sizes[0], threads_list[0], 1)
    times: dict[str, list[tuple[float, float]]] = {}
    try:
        for r in range(rounds):
            for batch, threads in configs if r % 2 == 0 else configs[::-1]:
                jobs = [("ours_" + name, cls) for name, cls in classes.items()] + [("imitation", None)]
                for who, cls in jobs if r % 2 == 0 else jobs[::-1]:
                    key = f"{who}_batch{batch}_threads{threads}"
                    if cls is not None:
                        times.setdefault(key, []).append(
                            _time_ours(cls, env, prefs, hidden, batch, threads, epochs)
                        )
                    elif peer is not None:
                        reply = peer.time(hidden, batch, threads, imitation_epochs)
                        times.setdefault(key, []).append((reply["wall"], reply["cpu"]))
                        out["imitation_peak_rss_mib"] = round(reply["peak_rss_mib"], 1)
    finally:
        if peer is not None:
            peer.close()
        tmp.cleanup()
    for key, ts in times.items():
        e = imitation_epochs if key.startswith("imitation") else epochs
        out[key] = round(n * e / statistics.median(w for w, _ in ts))  # per wall second
        out[key + "_per_cpu_s"] = round(n * e / statistics.median(c for _, c in ts))
    if peer is not None:
        for batch, threads in configs:
            ours, theirs = (
                f"ours_partial_return_batch{batch}_threads{threads}",
                f"imitation_batch{batch}_threads{threads}",
            )
            out[f"ratio_batch{batch}_threads{threads}"] = round(out[ours] / out[theirs], 1)
            out[f"ratio_batch{batch}_threads{threads}_per_cpu_s"] = round(
                out[ours + "_per_cpu_s"] / out[theirs + "_per_cpu_s"], 1
            )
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
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[256, 4096], help="throughput")
    parser.add_argument("--rounds", type=int, default=3, help="throughput: alternating rounds")
    parser.add_argument(
        "--imitation",
        default=None,
        help="throughput: python of imitation's venv (e.g. /work/venv-imitation/bin/python)",
    )
    parser.add_argument(
        "--imitation-epochs", type=int, default=1, help="throughput: imitation's epochs per timing"
    )
    args = parser.parse_args()
    if args.what == "throughput":
        record = throughput(
            args.pairs or 4000,
            5,
            args.batch_sizes,
            args.threads,
            imitation=args.imitation,
            imitation_epochs=args.imitation_epochs,
            rounds=args.rounds,
            hidden=tuple(args.hidden),
        )
        _emit({"what": "throughput", **record})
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
