#!/usr/bin/env python
"""Train DQN oracles (project venv) and export them venv-neutrally for both sides of the peer benchmark.

    python benchmarks/peers/train_oracles.py --env CartPole-v1 --out /work/peers-out/oracles
    python benchmarks/peers/train_oracles.py --env Acrobot-v1 --timesteps 40000 --out /work/peers-out/oracles

Per env: an SB3 ``DQN`` with the RL Zoo hyperparameters of :data:`rlhf.teachers.DQN_HYPERPARAMETERS`
(the project's oracle settings), trained for ``--timesteps`` with SB3's ``EvalCallback`` (every
``--eval-freq`` steps, 5 deterministic episodes) keeping the **best** checkpoint: DQN's last iterate
on CartPole is often far from its best (the project's own ``train_dqn_oracle``, which keeps the last
iterate, gave a greedy return of 18.4 on CartPole-v1 at seed 0 with the zoo budget; see docs/peers.md).
The chosen Q-network is exported as ``OUT/ENV/q_net.npz`` + ``OUT/ENV/oracle.json`` (:mod:`oracle`),
and the exported arrays' greedy policy is evaluated over ``--episodes`` fresh episodes (reset seeds
``1000 + i``) in this venv's Gymnasium: that is the oracle return both sides use as the ceiling.
The export is checked against SB3's network on the evaluation observations (max |ΔQ| printed).
``--from-checkpoint ZIP`` exports a saved DQN (e.g. the best checkpoint of an interrupted run; its
``num_timesteps`` is recorded) without training.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from oracle import load_oracle, save_oracle


def evaluate(oracle, env_id: str, episodes: int, seed0: int = 1000) -> tuple[list[float], np.ndarray]:  # type: ignore[no-untyped-def]
    import gymnasium as gym

    env = gym.make(env_id)
    returns, seen = [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed0 + i)
        total, done = 0.0, False
        while not done:
            seen.append(obs)
            obs, r, term, trunc, _ = env.step(int(oracle.greedy(obs[None])[0]))
            total += float(r)
            done = term or trunc
        returns.append(total)
    return returns, np.asarray(seen, dtype=np.float32)


class _Greedy:
    """``greedy(obs_batch)`` of an SB3 model (what :func:`evaluate` calls)."""

    def __init__(self, model) -> None:  # type: ignore[no-untyped-def]
        self.model = model

    def greedy(self, obs: np.ndarray) -> np.ndarray:
        return self.model.predict(obs, deterministic=True)[0]


def sb3_q(model, obs: np.ndarray) -> np.ndarray:  # type: ignore[no-untyped-def]
    import torch

    with torch.no_grad():
        return model.q_net(torch.as_tensor(obs, dtype=torch.float32)).numpy()


def sb3_version() -> str:
    import stable_baselines3

    return str(stable_baselines3.__version__)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", required=True, help="Gymnasium id with Box observations, Discrete actions")
    parser.add_argument("--out", type=Path, default=Path("/work/peers-out/oracles"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--timesteps", type=int, default=None, help="DQN steps (default: the zoo's)")
    parser.add_argument("--episodes", type=int, default=20, help="evaluation episodes (>= 20)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--eval-freq", type=int, default=2500, help="steps between checkpoint evaluations")
    parser.add_argument(
        "--from-checkpoint", type=Path, default=None, help="export this SB3 DQN .zip instead of training"
    )
    args = parser.parse_args()
    if args.episodes < 20:
        print(f"train_oracles: --episodes {args.episodes}; expected at least 20", file=sys.stderr)
        return 2
    import torch
    from stable_baselines3 import DQN
    from stable_baselines3.common.callbacks import EvalCallback
    from stable_baselines3.common.env_util import make_vec_env

    from rlhf.teachers import DQN_HYPERPARAMETERS

    torch.set_num_threads(args.threads)
    folder = args.out / args.env
    zoo = dict(DQN_HYPERPARAMETERS.get(args.env, {}))
    steps = int(zoo.pop("n_timesteps", 100_000) if args.timesteps is None else args.timesteps)
    zoo.pop("n_timesteps", None)
    if args.from_checkpoint is None:
        start = time.perf_counter()
        model = DQN("MlpPolicy", args.env, seed=args.seed, device="cpu", verbose=0, **zoo)
        eval_env = make_vec_env(args.env, n_envs=1, seed=args.seed + 1)
        callback = EvalCallback(
            eval_env,
            n_eval_episodes=5,
            eval_freq=args.eval_freq,
            best_model_save_path=str(folder / "sb3"),
            deterministic=True,
            verbose=0,
        )
        model.learn(total_timesteps=steps, callback=callback)
        seconds: float | None = time.perf_counter() - start
        last: float | None = float(np.mean(evaluate(_Greedy(model), args.env, args.episodes, seed0=5000)[0]))
        best_eval: float | None = float(callback.best_mean_reward)
        best = DQN.load(folder / "sb3" / "best_model.zip", device="cpu")
    else:  # export a checkpoint of an interrupted run (its training settings are then the flags')
        best = DQN.load(args.from_checkpoint, device="cpu")
        seconds = last = best_eval = None
        steps = int(best.num_timesteps)
    linears = [m for m in best.q_net.q_net if isinstance(m, torch.nn.Linear)]
    weights = [m.weight.detach().cpu().numpy().T for m in linears]
    biases = [m.bias.detach().cpu().numpy() for m in linears]
    info = {
        "env_id": args.env,
        "source": "SB3 DQN, RL Zoo hyperparameters (rlhf.teachers.DQN_HYPERPARAMETERS), best EvalCallback checkpoint",
        "seed": args.seed,
        "total_timesteps": steps,
        "from_checkpoint": None if args.from_checkpoint is None else str(args.from_checkpoint),
        "eval_freq": args.eval_freq,
        "hyperparameters": zoo,
        "best_eval_return_5_episodes": best_eval,
        "last_iterate_mean_return": last,
        "train_seconds": None if seconds is None else round(seconds, 1),
        "versions": {"stable_baselines3": sb3_version(), "torch": torch.__version__},
    }
    save_oracle(folder, weights, biases, info)
    oracle = load_oracle(folder)
    returns, seen = evaluate(oracle, args.env, args.episodes)
    gap = float(np.abs(oracle.q_values(seen) - sb3_q(best, seen)).max())
    info.update(
        mean_return=float(np.mean(returns)),
        std_return=float(np.std(returns)),
        n_eval_episodes=args.episodes,
        eval_seeds=[1000, 1000 + args.episodes - 1],
        export_max_abs_q_diff=gap,
    )
    save_oracle(folder, weights, biases, info)
    print(
        f"{args.env}: oracle return {np.mean(returns):.1f} ± {np.std(returns):.1f} over {args.episodes} "
        f"episodes (last iterate {last}); max |ΔQ| export vs SB3 {gap:.2e}; "
        f"{steps} steps, {seconds} s; load {os.getloadavg()[0]:.1f} -> {folder}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
