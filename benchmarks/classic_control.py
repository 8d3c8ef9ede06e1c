"""Issue 10's classic-control table (CartPole-v1, Acrobot-v1, MountainCar-v0): oracles and results.

``adopt-oracle``: turn an SB3 ``DQN`` checkpoint (e.g. the best ``EvalCallback`` checkpoint of
``benchmarks/peers``' oracle training) into the oracle folder of ``train.py neural --oracle cached
--oracle-dir DIR`` (``model.zip`` + ``config.json`` in :mod:`rlhf.teachers.dqn`'s format), after
measuring its greedy return over 20 episodes the way :func:`rlhf.teachers.train_dqn_oracle` does
(evaluation env seeded ``seed + 1``)::

    python benchmarks/classic_control.py adopt-oracle --env CartPole-v1 \\
        --model /work/peers-out/oracles/CartPole-v1/sb3/best_model.zip --out /work/runs-classic10/oracles/CartPole-v1

``table``: the markdown tables of true returns (mean ± std over seeds, and every seed's) of runs,
finished or not (read from their ``phases/``), with the oracle's return as the ceiling::

    python benchmarks/classic_control.py table /work/runs-classic10/cartpole ...

``coverage``: how much of the oracle's own trajectories the segments of each source cover (per
observation entry, the 1-99 % range of the segments' observations, and the distance from each state of
the greedy oracle to the nearest segment observation, in units of the oracle states' standard
deviation per entry)::

    python benchmarks/classic_control.py coverage --env CartPole-v1 --oracle-dir /work/runs-classic10/oracles/CartPole-v1

``diagnose``: refit a run's learners for one seed (the same bytes as the run) and compare the learned
return (the sum of r̂ or Â* over an episode) of the oracle's episodes with that of a random policy's,
whose episodes end early — what PPO on the learned reward is asked to prefer::

    python benchmarks/classic_control.py diagnose /work/runs-classic10/cartpole --seed 0

Only adopt checkpoints you trust: SB3 model files may hold pickled Python objects.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from rlhf.experiments.neural_report import METHODS
from rlhf.io import read_json, write_json


def adopt_oracle(
    env_id: str, model_path: Path, out: Path, seed: int = 0, episodes: int = 20
) -> dict[str, Any]:
    import gymnasium as gym
    import stable_baselines3
    import torch
    from stable_baselines3 import DQN
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.evaluation import evaluate_policy

    from rlhf.teachers.dqn import ORACLE_FORMAT, ORACLE_FORMAT_VERSION

    torch.set_num_threads(1)
    model = DQN.load(model_path, device="cpu")
    start = time.process_time()
    returns, _ = evaluate_policy(
        model,
        make_vec_env(env_id, n_envs=1, seed=seed + 1),
        n_eval_episodes=episodes,
        deterministic=True,
        return_episode_rewards=True,
    )
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / ".model.tmp.zip"
    shutil.copyfile(model_path, tmp)
    os.replace(tmp, out / "model.zip")
    config = {
        "format": ORACLE_FORMAT,
        "format_version": ORACLE_FORMAT_VERSION,
        "settings": {"env_id": env_id, "adopted_from": str(model_path), "eval_seed": seed + 1},
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
        "n_eval_episodes": episodes,
        "eval_cpu_seconds": round(time.process_time() - start, 2),
        "versions": {
            "stable_baselines3": stable_baselines3.__version__,
            "torch": torch.__version__,
            "gymnasium": gym.__version__,
        },
    }
    write_json(out / "config.json", config)  # last: a folder without it is not an oracle
    return config


def coverage(env_id: str, oracle_dir: Path, n_pairs: int, epsilon: float, episodes: int = 5) -> str:
    import torch
    from scipy.spatial import cKDTree
    from stable_baselines3.common.env_util import make_vec_env

    from rlhf.experiments.neural import NeuralConfig, Oracle, collect_segment_pairs, make_env
    from rlhf.rollouts import collect_trajectories
    from rlhf.teachers import DQNAdvantageOracle

    torch.set_num_threads(1)
    dqn = DQNAdvantageOracle.load(oracle_dir, device="cpu")
    oracle = Oracle(dqn, "cached", dqn.mean_return)
    greedy = np.concatenate(
        [
            t.observations
            for t in collect_trajectories(
                make_vec_env(env_id, n_envs=1, seed=7), dqn, episodes * 500, np.random.default_rng(7)
            )
        ]
    )
    lines = [f"{env_id}: the greedy oracle's {len(greedy)} states, 1-99 % per entry:"]
    lines.append(
        "  oracle  " + "  ".join(f"[{a:+.2f}, {b:+.2f}]" for a, b in np.percentile(greedy, [1, 99], axis=0).T)
    )
    for source, eps in (("random", 0.0), ("oracle", epsilon)):
        config = NeuralConfig(env_id, n_pairs=n_pairs, segment_policy=source, segment_epsilon=eps)  # type: ignore[arg-type]
        first, second = collect_segment_pairs(config, make_env(config), oracle, 0)
        obs = np.concatenate([first.observations, second.observations]).reshape(-1, greedy.shape[1])
        scale = greedy.std(axis=0) + 1e-8
        dist, _ = cKDTree(obs / scale).query(greedy / scale)
        near = np.percentile(dist, [50, 95])
        ranges = "  ".join(f"[{a:+.2f}, {b:+.2f}]" for a, b in np.percentile(obs, [1, 99], axis=0).T)
        name = source if source == "random" else f"oracle, eps={eps}"
        lines.append(
            f"  {name:<15} {ranges}   distance of a greedy-oracle state to the nearest segment state "
            f"(in the oracle's standard deviations): median {near[0]:.3f}, 95 % {near[1]:.3f}"
        )
    return "\n".join(lines)


def _episodes(env_id: str, policy: Any, n: int, seed: int) -> list[Any]:
    from stable_baselines3.common.env_util import make_vec_env

    from rlhf.rollouts import collect_trajectories

    trajectories = collect_trajectories(
        make_vec_env(env_id, n_envs=1, seed=seed), policy, n * 500, np.random.default_rng(seed)
    )
    return trajectories[:n]


class ConstantAction:
    """Always the same action (SB3's predict contract): on CartPole it ends an episode within ~10 steps."""

    def __init__(self, action: int) -> None:
        self.action = action

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = False
    ) -> tuple[Any, Any]:
        return np.full(np.asarray(observation).shape[0], self.action, dtype=np.int64), state


def diagnose(run: Path, seed: int, episodes: int = 10) -> str:
    import dataclasses

    import torch

    from rlhf.experiments.neural import NeuralConfig, Oracle, fit_learners, make_env
    from rlhf.teachers import DQNAdvantageOracle

    torch.set_num_threads(1)
    stored = read_json(run / "config.json")
    names = {f.name for f in dataclasses.fields(NeuralConfig)}
    kwargs = {k: v for k, v in stored.items() if k in names}
    config = NeuralConfig(**{**kwargs, "hidden_sizes": tuple(kwargs["hidden_sizes"])})
    dqn = DQNAdvantageOracle.load(Path(config.oracle_dir or run / "oracle"), device="cpu")
    oracle = Oracle(dqn, "cached", dqn.mean_return)
    advantage, regret, n_pairs = fit_learners(config, make_env(config), seed, oracle)
    lines = [
        f"{config.env_id}, seed {seed}, {n_pairs} pairs: per episode, mean ± std over {episodes} episodes"
    ]
    lines.append(
        "| policy | length | true return | Σ Â* (partial-return fit) | Σ r̂ (regret fit) | Σ max_a Â* |"
    )
    lines.append("|---|---|---|---|---|---|")
    policies: list[tuple[str, Any]] = [("oracle (greedy)", dqn), ("random", None)]
    policies += [(f"always action {a}", ConstantAction(a)) for a in range(dqn.n_actions)]
    for name, policy in policies:
        rows = []
        for t in _episodes(config.env_id, policy, episodes, 100 + seed):
            obs, act = t.observations[:-1], t.actions
            adv, rew = advantage.action_values(obs), regret.action_values(obs)
            idx = np.arange(len(act))
            rows.append(
                (
                    len(act),
                    float(np.sum(t.rewards)),
                    adv[idx, act].sum(),
                    rew[idx, act].sum(),
                    adv.max(axis=1).sum(),
                )
            )
        a = np.asarray(rows)
        cells = " | ".join(f"{m:.2f} ± {s:.2f}" for m, s in zip(a.mean(axis=0), a.std(axis=0), strict=True))
        lines.append(f"| {name} | {cells} |")
    return "\n".join(lines)


def _method_returns(run: Path) -> tuple[dict[str, Any], dict[str, dict[int, float]]]:
    """The run's config and, per method, the true return of every seed stored in ``phases/``."""
    config = read_json(run / "config.json")
    returns: dict[str, dict[int, float]] = {name: {} for name in METHODS}
    for seed in config["seeds"]:
        for name in METHODS:
            path = run / "phases" / f"seed{seed}_{name}.json"
            if path.is_file():
                returns[name][int(seed)] = float(read_json(path)["values"]["true_return"])
    return config, returns


def table(runs: list[Path]) -> str:
    """One row per run: the oracle's return and, per method, mean ± std over the seeds finished (the
    number of seeds in brackets where it is not all of them)."""
    head = "| env | segments | oracle (ceiling) | " + " | ".join(METHODS) + " |"
    lines = [head, "|" + "---|" * (3 + len(METHODS))]
    for run in runs:
        config, returns = _method_returns(run)
        oracle_dir = Path(config.get("oracle_dir") or run / "oracle")
        oracle = read_json(oracle_dir / "config.json")
        cells = []
        for name in METHODS:
            values = list(returns[name].values())
            n = (
                ""
                if len(values) == len(config["seeds"])
                else f" ({len(values)} of {len(config['seeds'])} seeds)"
            )
            cells.append(f"{np.mean(values):.1f} ± {np.std(values):.1f}{n}" if values else "not run yet")
        source = config["segment_policy"]
        if source == "oracle":
            source = f"oracle, ε = {config['segment_epsilon']}"
        lines.append(
            f"| {config['env_id']} | {source} | {oracle['mean_return']:.1f} ± {oracle['std_return']:.1f} | "
            + " | ".join(cells)
            + " |"
        )
    return "\n".join(lines)


def per_seed(runs: list[Path]) -> str:
    """Every seed's true return per method."""
    lines = ["| env | seed | " + " | ".join(METHODS) + " |", "|" + "---|" * (2 + len(METHODS))]
    for run in runs:
        config, returns = _method_returns(run)
        for seed in config["seeds"]:
            cells = [f"{returns[m][seed]:.1f}" if seed in returns[m] else "—" for m in METHODS]
            lines.append(f"| {config['env_id']} | {seed} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="what", required=True)
    adopt = sub.add_parser("adopt-oracle")
    adopt.add_argument("--env", required=True)
    adopt.add_argument("--model", type=Path, required=True)
    adopt.add_argument("--out", type=Path, required=True)
    cov = sub.add_parser("coverage")
    cov.add_argument("--env", required=True)
    cov.add_argument("--oracle-dir", type=Path, required=True)
    cov.add_argument("--n-pairs", type=int, default=5000)
    cov.add_argument("--epsilon", type=float, default=0.5)
    diag = sub.add_parser("diagnose")
    diag.add_argument("run", type=Path)
    diag.add_argument("--seed", type=int, default=0)
    tab = sub.add_parser("table")
    tab.add_argument("runs", type=Path, nargs="+")
    args = parser.parse_args(argv)
    if args.what == "adopt-oracle":
        config = adopt_oracle(args.env, args.model, args.out)
        print(
            f"{args.env}: greedy return {config['mean_return']:.2f} ± {config['std_return']:.2f} over "
            f"{config['n_eval_episodes']} episodes -> {args.out}"
        )
    elif args.what == "diagnose":
        print(diagnose(args.run, args.seed))
    elif args.what == "coverage":
        print(coverage(args.env, args.oracle_dir, args.n_pairs, args.epsilon))
    else:
        print(table(args.runs))
        print()
        print(per_seed(args.runs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
