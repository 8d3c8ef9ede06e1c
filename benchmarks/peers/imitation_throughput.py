#!/usr/bin/env python
"""Throughput of imitation's reward trainer (``BasicRewardTrainer``), in pair-epochs per second.

Runs in imitation's venv (``benchmarks/peers/setup_imitation_venv.sh``), never the project's::

    /work/venv-imitation/bin/python benchmarks/peers/imitation_throughput.py --threads 2
    /work/venv-imitation/bin/python benchmarks/peers/imitation_throughput.py --lengths 3 50 --pairs 2000

What is timed: ``BasicRewardTrainer.train(dataset, epoch_multiplier=E)`` (one call, ``epochs=1``,
imitation's defaults otherwise: batch 32, AdamW lr 1e-3, ``CrossEntropyRewardLoss`` over
``PreferenceModel``) on a ``PreferenceDataset`` of ``--pairs`` fragment pairs of length L cut from
random-policy CartPole-v1 episodes (Gymnasium 0.29 here), labelled by imitation's
``SyntheticGatherer`` (noiseless). Two reward nets: imitation's default ``BasicRewardNet``
(state + action, ``hid_sizes=(32, 32)``) and the same with ``hid_sizes=(64, 64)`` (the "2×64 MLP"
of the project's throughput target), each at every ``--threads`` value (``torch.set_num_threads``).
pair-epochs/s = pairs × E / seconds. Each (net, threads) configuration is warmed up once (untimed:
torch's lazy imports and first-call costs), then all are timed in alternating order for ``--rounds``
rounds; the median per configuration is printed, with the load average before and after and the
process' peak resident memory (``ru_maxrss``, whole process, so it includes torch itself; the
resident size before the timed rounds is printed beside it). Beside the wall-clock rate, the rate per
second of process CPU time (``time.process_time``) is printed: on a machine shared with other jobs
it approximates what one free core would do (for 1 thread; with 2 threads, spinning OpenMP threads
burn CPU time too, so that figure is a lower bound). On a machine whose load exceeds its
cores, 2 torch threads can be much slower than 1 (OpenMP threads wait for each other); both are shown.

``--serve PAIRS.npz``: the timing half of ``python benchmarks/neural.py throughput --imitation PYTHON``
(the project's benchmark runs this script in imitation's venv as a subprocess, so both trainers are
timed alternately in one run on the **same** pairs). The file holds ``first_obs`` / ``second_obs``
``(N, L+1, D)`` float32, ``first_acts`` / ``second_acts`` ``(N, L)`` int64, ``labels`` ``(N,)`` and
``n_actions``; the pairs become imitation fragments (``TrajectoryWithRew``, rewards 0: the trainer does
not read them). After an untimed warm-up it prints ``{"ready": ...}``; then every request line on stdin,
``{"hidden": [64, 64], "batch_size": 256, "epochs": 1, "threads": 1}``, is answered with one JSON line
``{"wall": s, "cpu": s, "pairs": N, "epochs": E, "peak_rss_mib": ...}`` (``BasicRewardTrainer`` with
that ``batch_size``, ``BasicRewardNet(hid_sizes=hidden)``, imitation's defaults otherwise). An empty
line ends it.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

os.environ.setdefault("TQDM_DISABLE", "1")  # the trainer's progress bar would dominate the log

import gymnasium as gym
import numpy as np
import torch
from imitation.algorithms import preference_comparisons as pc
from imitation.data import types
from imitation.rewards.reward_nets import BasicRewardNet
from imitation.util import logger as imit_logger


def random_episodes(env_id: str, n_steps: int, seed: int) -> list[types.TrajectoryWithRew]:
    """Random-policy episodes of ``env_id`` with at least ``n_steps`` transitions in all."""
    env = gym.make(env_id)
    env.action_space.seed(seed)
    trajs, total, ep = [], 0, 0
    while total < n_steps:
        obs, _ = env.reset(seed=seed + ep)
        ep += 1
        o, a, r = [obs], [], []
        done = term = False
        while not done:
            act = env.action_space.sample()
            obs, rew, term, trunc, _ = env.step(act)
            o.append(obs)
            a.append(act)
            r.append(rew)
            done = term or trunc
        trajs.append(
            types.TrajectoryWithRew(
                obs=np.asarray(o, dtype=np.float32),
                acts=np.asarray(a),
                infos=None,
                terminal=bool(term),
                rews=np.asarray(r, dtype=np.float32),
            )
        )
        total += len(a)
    return trajs


def make_dataset(env_id: str, n_pairs: int, length: int, seed: int) -> tuple[pc.PreferenceDataset, gym.Env]:
    rng = np.random.default_rng(seed)
    trajs = random_episodes(env_id, 4 * n_pairs * length + 1000, seed)
    quiet = imit_logger.configure(format_strs=[])
    frags = pc.RandomFragmenter(rng=rng, warning_threshold=0, custom_logger=quiet)(trajs, length, n_pairs)
    prefs = pc.SyntheticGatherer(temperature=0, sample=False, custom_logger=quiet)(frags).astype(np.float32)
    dataset = pc.PreferenceDataset()
    dataset.push(frags, prefs)
    return dataset, gym.make(env_id)


def time_trainer(
    dataset: pc.PreferenceDataset,
    env: gym.Env,
    hidden: tuple[int, ...],
    epochs: int,
    seed: int,
    batch_size: int = 32,
) -> tuple[float, float]:
    """``(wall seconds, process CPU seconds)`` of one ``trainer.train`` call."""
    torch.manual_seed(seed)
    net = BasicRewardNet(env.observation_space, env.action_space, hid_sizes=hidden)
    trainer = pc.BasicRewardTrainer(
        pc.PreferenceModel(net),
        pc.CrossEntropyRewardLoss(),
        rng=np.random.default_rng(seed),
        batch_size=batch_size,
        custom_logger=imit_logger.configure(format_strs=[]),
    )
    start, cpu = time.perf_counter(), time.process_time()
    trainer.train(dataset, epoch_multiplier=float(epochs))
    return time.perf_counter() - start, time.process_time() - cpu


def small(dataset: pc.PreferenceDataset, n: int = 64) -> pc.PreferenceDataset:
    (first, second), prefs = dataset[:n]
    out = pc.PreferenceDataset()
    out.push(list(zip(first, second)), np.asarray(prefs, dtype=np.float32))
    return out


def fragments_from_file(path: Path) -> tuple[pc.PreferenceDataset, gym.spaces.Box, gym.spaces.Discrete]:
    """The pairs of a ``--serve`` file as imitation's ``PreferenceDataset`` (and the spaces)."""
    with np.load(path, allow_pickle=False) as f:
        arrays = {
            k: f[k] for k in ("first_obs", "first_acts", "second_obs", "second_acts", "labels", "n_actions")
        }
    n, length1, dim = arrays["first_obs"].shape

    def frag(obs: np.ndarray, acts: np.ndarray) -> types.TrajectoryWithRew:
        return types.TrajectoryWithRew(
            obs=obs.astype(np.float32), acts=acts.astype(np.int64), infos=None, terminal=False,
            rews=np.zeros(length1 - 1, dtype=np.float32),
        )  # fmt: skip

    pairs = [
        (frag(arrays["first_obs"][i], arrays["first_acts"][i]), frag(arrays["second_obs"][i], arrays["second_acts"][i]))
        for i in range(n)
    ]  # fmt: skip
    dataset = pc.PreferenceDataset()
    dataset.push(pairs, arrays["labels"].astype(np.float32))
    obs_space = gym.spaces.Box(-np.inf, np.inf, (dim,), np.float32)
    return dataset, obs_space, gym.spaces.Discrete(int(arrays["n_actions"]))


def serve(path: Path) -> int:
    dataset, obs_space, act_space = fragments_from_file(path)
    env: Any = SimpleNamespace(observation_space=obs_space, action_space=act_space)  # all time_trainer reads
    torch.set_num_threads(1)
    time_trainer(small(dataset), env, (64, 64), 1, 0)  # warm-up, untimed
    print(json.dumps({"ready": True, "pairs": len(dataset), "imitation": __import__("imitation").__version__,
                      "torch": torch.__version__}), flush=True)  # fmt: skip
    for line in sys.stdin:
        if not line.strip():
            break
        req = json.loads(line)
        torch.set_num_threads(int(req["threads"]))
        wall, cpu = time_trainer(
            dataset, env, tuple(req["hidden"]), int(req["epochs"]), 0, batch_size=int(req["batch_size"])
        )
        reply = {
            "wall": wall,
            "cpu": cpu,
            "pairs": len(dataset),
            "epochs": int(req["epochs"]),
            "peak_rss_mib": rss_mib(),
        }
        print(json.dumps(reply), flush=True)
    return 0


def rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="CartPole-v1")
    parser.add_argument("--pairs", type=int, default=2000)
    parser.add_argument("--lengths", type=int, nargs="+", default=[3, 50], help="fragment lengths L")
    parser.add_argument("--epochs", type=int, default=3, help="epochs per timed call")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, nargs="+", default=[2, 1], help="torch.set_num_threads values")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    parser.add_argument("--serve", type=Path, default=None, help="time requests on these pairs (see above)")
    args = parser.parse_args()
    if args.serve is not None:
        return serve(args.serve)
    if min(args.pairs, args.epochs, args.rounds, *args.threads, *args.lengths) < 1:
        print(
            "imitation_throughput: --pairs, --lengths, --epochs, --rounds, --threads must be >= 1",
            file=sys.stderr,
        )
        return 2
    import imitation

    load0 = os.getloadavg()
    print(
        f"imitation {imitation.__version__}, torch {torch.__version__}, gymnasium {gym.__version__}; "
        f"torch threads {args.threads}; {os.cpu_count()} cores; load {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}"
    )
    nets = {"32x32 (default)": (32, 32), "64x64": (64, 64)}
    configs = [(name, t) for t in args.threads for name in nets]
    rows = []
    for length in args.lengths:
        dataset, env = make_dataset(args.env, args.pairs, length, args.seed)
        for name, t in configs:  # warm-up, untimed: torch's lazy imports and first-call costs
            torch.set_num_threads(t)
            time_trainer(small(dataset), env, nets[name], 1, args.seed)
        rss_before = rss_mib()
        times: dict[tuple[str, int], list[tuple[float, float]]] = {c: [] for c in configs}
        for r in range(args.rounds):
            for name, t in configs if r % 2 == 0 else configs[::-1]:
                torch.set_num_threads(t)
                times[name, t].append(time_trainer(dataset, env, nets[name], args.epochs, args.seed + r))
        for (name, t), ts in times.items():
            walls, cpus = [w for w, _ in ts], [c for _, c in ts]
            rate = args.pairs * args.epochs / statistics.median(walls)
            cpu_rate = args.pairs * args.epochs / statistics.median(cpus)
            rows.append(
                {"net": name, "threads": t, "L": length, "pair_epochs_per_s": rate,
                 "pair_epochs_per_cpu_s": cpu_rate, "seconds": walls, "cpu_seconds": cpus}
            )  # fmt: skip
            print(
                f"L={length:<3} BasicRewardNet {name:<16} threads {t}: {rate:8.0f} pair-epochs/s wall, "
                f"{cpu_rate:8.0f} per CPU-second  (median of {len(ts)} x {args.pairs} pairs x {args.epochs} "
                f"epochs; wall s: {', '.join(f'{x:.2f}' for x in walls)})"
            )
        print(f"L={length:<3} peak RSS {rss_mib():.0f} MiB (before training this L: {rss_before:.0f} MiB)")
    load1 = os.getloadavg()
    print(f"load after {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")
    if args.json is not None:
        out = {
            "args": vars(args) | {"json": str(args.json)},
            "load_before": load0,
            "load_after": load1,
            "peak_rss_mib": rss_mib(),
            "rows": rows,
        }
        tmp = args.json.with_name(f".{args.json.name}.tmp")
        tmp.write_text(json.dumps(out, indent=2) + "\n")
        os.replace(tmp, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
