"""Stable-Baselines3 DQN / PPO on learned rewards (thesis §7: RL on ``r̂`` or on ``Â*`` used as reward).

:func:`make_learned_reward_vec_env` builds a vectorised env whose reward is a learned one
(:class:`rlhf.wrappers.LearnedRewardWrapper` inside SB3's ``Monitor``, so ``rollout/ep_rew_mean`` is
the return under the *learned* reward, the one the agent optimises); :func:`train_sb3` trains DQN or
PPO on it and returns the model, logging ``rollout/ep_true_rew_mean`` (the true return of the training
episodes, :class:`rlhf.callbacks.TrueRewardCallback`) beside it. For a learning curve under the true
reward, pass a :class:`rlhf.callbacks.PolicyEvaluationCallback` in ``callbacks`` and read its
``curve`` afterwards::

    curve = PolicyEvaluationCallback(PolicyEvaluator.from_mdp(mdp), eval_freq=2000)
    model = train_sb3("ppo", "delivery_env/Delivery-v0", 60_000, reward=LinearFeatureReward(w), callbacks=[curve])
    steps, scaled = curve.curve

``Discrete`` observations are one-hot encoded by SB3's ``MlpPolicy`` itself.

Default hyper-parameters (:data:`PPO_DEFAULTS`, :data:`DQN_DEFAULTS`) were chosen for ~100-state
gridworlds such as ``delivery_env/Delivery-v0`` on a CPU: with the true reward, PPO (8 envs) reached
a scaled return ≥ 0.996 after 15k–30k steps in our tuning runs (100k steps took 12 s on 2 cores); DQN
is slower per step (one gradient step every 4 env steps) and learns more slowly (0.79 after 30k steps). Both use γ = 0.99 for learning (the evaluation stays at the evaluator's γ).
"""

from __future__ import annotations

import os
from typing import Any, Callable, Literal

import gymnasium as gym
import torch
from stable_baselines3 import DQN, PPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import VecEnv

from rlhf.callbacks import TqdmCallback, TrueRewardCallback, folderless_logger
from rlhf.wrappers import LearnedReward, LearnedRewardWrapper

__all__ = [
    "DQN_DEFAULTS",
    "PPO_DEFAULTS",
    "SB3Algorithm",
    "make_learned_reward_vec_env",
    "train_sb3",
]

SB3Algorithm = Literal["dqn", "ppo"]

PPO_DEFAULTS: dict[str, Any] = {
    "n_envs": 8,
    "n_steps": 128,
    "batch_size": 256,
    "n_epochs": 4,
    "learning_rate": 1e-3,
    "gamma": 0.99,
    "ent_coef": 0.01,
    "policy_kwargs": {"net_arch": [64, 64]},
}
"""PPO for ~100-state gridworlds: 8 envs × 128 steps per update (1024), 4 epochs of minibatch 256."""

DQN_DEFAULTS: dict[str, Any] = {
    "n_envs": 1,
    "learning_rate": 5e-4,
    "buffer_size": 50_000,
    "learning_starts": 1_000,
    "batch_size": 64,
    "train_freq": 4,
    "target_update_interval": 1_000,
    "exploration_fraction": 0.2,
    "exploration_final_eps": 0.05,
    "gamma": 0.99,
    "policy_kwargs": {"net_arch": [64, 64]},
}
"""DQN for ~100-state gridworlds: a 50k replay buffer, ε from 1 to 0.05 over the first 20 % of steps."""

_ALGORITHMS: dict[str, tuple[type[BaseAlgorithm], dict[str, Any]]] = {
    "dqn": (DQN, DQN_DEFAULTS),
    "ppo": (PPO, PPO_DEFAULTS),
}


def make_learned_reward_vec_env(
    env: str | Callable[[], gym.Env[Any, Any]],
    reward: LearnedReward | None = None,
    *,
    n_envs: int = 1,
    seed: int | None = None,
) -> VecEnv:
    """A ``DummyVecEnv`` of ``n_envs`` copies of ``env`` with a learned reward.

    Args:
        env: a registered env id (``"delivery_env/Delivery-v0"``) or a factory returning a fresh env.
        reward: a :class:`~rlhf.wrappers.RewardTable` or :class:`~rlhf.wrappers.LinearFeatureReward`,
            or None for the env's own reward.
        n_envs: number of parallel copies.
        seed: seeds copy ``i`` with ``seed + i`` (SB3's ``make_vec_env``).

    Raises:
        ValueError: as :class:`~rlhf.wrappers.LearnedRewardWrapper`, or if ``n_envs < 1``.
    """
    if n_envs < 1:
        raise ValueError(f"n_envs: expected at least 1, got {n_envs}")
    if reward is not None:
        # Fail here, with a clear message, rather than inside a worker.
        probe = gym.make(env) if isinstance(env, str) else env()
        LearnedRewardWrapper(probe, reward)
        probe.close()

    def wrap(e: gym.Env[Any, Any]) -> gym.Env[Any, Any]:
        return e if reward is None else LearnedRewardWrapper(e, reward)

    # make_vec_env puts Monitor directly on the env, so wrap *before* it: Monitor then sees the
    # learned reward (the one optimised), while info["original_reward"] keeps the env's.
    factory = (lambda: wrap(gym.make(env))) if isinstance(env, str) else (lambda: wrap(env()))
    return make_vec_env(factory, n_envs=n_envs, seed=seed)


def train_sb3(
    algorithm: SB3Algorithm,
    env: str | Callable[[], gym.Env[Any, Any]],
    total_timesteps: int,
    *,
    reward: LearnedReward | None = None,
    callbacks: list[BaseCallback] | None = None,
    seed: int | None = None,
    tensorboard_log: str | os.PathLike[str] | None = None,
    tb_log_name: str | None = None,
    progress_bar: bool = False,
    logger: Logger | None = None,
    torch_threads: int | None = 1,
    verbose: int = 0,
    **overrides: Any,
) -> BaseAlgorithm:
    """Train SB3 DQN or PPO on a learned reward; return the model.

    Every run logs ``rollout/ep_true_rew_mean`` (true return of the training episodes) next to SB3's
    ``rollout/ep_rew_mean`` (learned reward). For a learning curve under the true reward pass a
    :class:`rlhf.callbacks.PolicyEvaluationCallback` in ``callbacks`` (see the module docstring).

    Args:
        algorithm: ``"dqn"`` or ``"ppo"``.
        env: env id or factory (``Discrete`` observations and actions).
        total_timesteps: env steps (summed over the vectorised copies).
        reward: the learned reward (None: the env's own).
        callbacks: extra SB3 callbacks (e.g. a ``PolicyEvaluationCallback``).
        seed: seeds SB3 (its global ``random``/``numpy``/``torch`` seeding) and the envs.
        tensorboard_log: TensorBoard folder (run subfolder ``<tb_log_name>_1``).
        tb_log_name: TensorBoard run name (default: the algorithm's name).
        progress_bar: show a tqdm bar.
        logger: an SB3 logger to use instead of one configured from ``tensorboard_log`` (e.g.
            ``configure(folder, ["tensorboard", "csv"])``). With neither, nothing is written to disk
            (:func:`rlhf.callbacks.folderless_logger`; SB3's default would make an ``SB3-<date>`` temp
            folder).
        torch_threads: torch intra-op threads while training, restored afterwards (1 is fastest for
            these tiny networks and avoids oversubscribing a shared CPU); None leaves torch's setting.
        verbose: SB3 verbosity.
        **overrides: hyper-parameters replacing :data:`PPO_DEFAULTS` / :data:`DQN_DEFAULTS`
            (``n_envs`` included).

    Raises:
        ValueError: on an unknown algorithm or a bad budget.
    """
    if algorithm not in _ALGORITHMS:
        raise ValueError(f"algorithm: expected one of {tuple(_ALGORITHMS)}, got {algorithm!r}")
    if isinstance(total_timesteps, bool) or int(total_timesteps) != total_timesteps or total_timesteps < 0:
        raise ValueError(f"total_timesteps: expected a non-negative integer, got {total_timesteps}")
    if torch_threads is not None and torch_threads < 1:
        raise ValueError(f"torch_threads: expected None or >= 1, got {torch_threads}")
    cls, defaults = _ALGORITHMS[algorithm]
    params = {**defaults, **overrides}
    n_envs = int(params.pop("n_envs", 1))
    vec_env = make_learned_reward_vec_env(env, reward, n_envs=n_envs, seed=seed)
    model = cls(
        "MlpPolicy",
        vec_env,
        seed=seed,
        device="cpu",
        verbose=verbose,
        tensorboard_log=None if tensorboard_log is None else str(tensorboard_log),
        **params,
    )
    if logger is None and tensorboard_log is None:
        logger = folderless_logger(verbose)
    if logger is not None:
        model.set_logger(logger)
    all_callbacks: list[BaseCallback] = [TrueRewardCallback(), *(callbacks or [])]
    if progress_bar:
        all_callbacks.append(TqdmCallback(total=int(total_timesteps), desc=algorithm.upper()))
    threads = torch.get_num_threads()
    if torch_threads is not None:
        torch.set_num_threads(int(torch_threads))
    try:
        model.learn(
            int(total_timesteps), callback=all_callbacks, tb_log_name=tb_log_name or algorithm.upper()
        )
    finally:
        torch.set_num_threads(threads)
        vec_env.close()
    return model
