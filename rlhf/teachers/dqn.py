"""The DQN advantage oracle: ``A*(s, a) ≈ Q(s, a) − max_a' Q(s, a')`` of an SB3 ``DQN`` trained once on
the true reward and cached in a run folder (:func:`train_dqn_oracle`)."""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rlhf.io import read_json, write_json
from rlhf.rollouts import RolloutSegments

__all__ = [
    "DQN_HYPERPARAMETERS",
    "ORACLE_FORMAT",
    "ORACLE_FORMAT_VERSION",
    "DQNAdvantageOracle",
    "train_dqn_oracle",
]


# Hyperparameters of RL Baselines3 Zoo (hyperparams/dqn.yml) for the classic-control envs.
DQN_HYPERPARAMETERS: dict[str, dict[str, Any]] = {
    "CartPole-v1": {
        "learning_rate": 2.3e-3, "batch_size": 64, "buffer_size": 100_000, "learning_starts": 1000,
        "gamma": 0.99, "target_update_interval": 10, "train_freq": 256, "gradient_steps": 128,
        "exploration_fraction": 0.16, "exploration_final_eps": 0.04,
        "policy_kwargs": {"net_arch": [256, 256]}, "n_timesteps": 50_000,
    },
    "MountainCar-v0": {
        "learning_rate": 4e-3, "batch_size": 128, "buffer_size": 10_000, "learning_starts": 1000,
        "gamma": 0.98, "target_update_interval": 600, "train_freq": 16, "gradient_steps": 8,
        "exploration_fraction": 0.2, "exploration_final_eps": 0.07,
        "policy_kwargs": {"net_arch": [256, 256]}, "n_timesteps": 120_000,
    },
    "Acrobot-v1": {
        "learning_rate": 6.3e-4, "batch_size": 128, "buffer_size": 50_000, "learning_starts": 0,
        "gamma": 0.99, "target_update_interval": 250, "train_freq": 4, "gradient_steps": -1,
        "exploration_fraction": 0.12, "exploration_final_eps": 0.1,
        "policy_kwargs": {"net_arch": [256, 256]}, "n_timesteps": 100_000,
    },
}  # fmt: skip
"""Per env id: SB3 ``DQN`` keyword arguments plus the zoo's ``n_timesteps`` (the default budget)."""

ORACLE_FORMAT = "rlhf.dqn_advantage_oracle"
ORACLE_FORMAT_VERSION = 1


class DQNAdvantageOracle:
    """``A*(s, a) ≈ Q(s, a) − max_a' Q(s, a')`` of a trained SB3 ``DQN`` (Eq. 5's −regret per transition).

    By construction ``max_a A*(s, a) = 0`` in every state. It is also a policy (``predict`` is the DQN's,
    greedy on ``Q``): the ceiling to compare learned behaviour against. Build it with
    :func:`train_dqn_oracle` (trains once, then loads from its run folder) or :meth:`load`.

    Args:
        model: a trained ``stable_baselines3.DQN``.
        config: the run folder's ``config.json`` content (settings and measured return).
    """

    def __init__(self, model: Any, config: Mapping[str, Any] | None = None) -> None:
        from stable_baselines3 import DQN

        if not isinstance(model, DQN):
            raise TypeError(
                f"DQNAdvantageOracle: expected a stable_baselines3.DQN, got {type(model).__name__}"
            )
        self.model = model
        self.config: dict[str, Any] = dict(config or {})
        self.n_actions = int(model.action_space.n)  # type: ignore[attr-defined]

    @property
    def mean_return(self) -> float | None:
        """Mean return of the greedy agent over the evaluation episodes (``config.json``)."""
        value = self.config.get("mean_return")
        return None if value is None else float(value)

    def q_values(self, observations: NDArray[Any], batch_size: int = 65_536) -> NDArray[np.float64]:
        """``(n, A)``: ``Q(o, ·)`` for a batch of observations ``(n, *obs_shape)``."""
        import torch

        obs = np.asarray(observations)
        n = obs.shape[0]
        out = np.zeros((n, self.n_actions))
        self.model.policy.set_training_mode(False)
        with torch.no_grad():
            for lo in range(0, n, batch_size):
                tensor, _ = self.model.policy.obs_to_tensor(obs[lo : lo + batch_size])
                out[lo : lo + batch_size] = self.model.q_net(tensor).cpu().numpy()
        return out

    def advantages(self, observations: NDArray[Any]) -> NDArray[np.float64]:
        """``(n, A)``: ``Q(o, a) − max_a' Q(o, a')`` (≤ 0, max 0)."""
        q = self.q_values(observations)
        return np.asarray(q - q.max(axis=1, keepdims=True), dtype=np.float64)

    def transition_advantages(self, segments: RolloutSegments) -> NDArray[np.float64]:
        """``(N, L)``: ``A*(o_t, a_t)``; 0 where absorbing."""
        if segments.n_actions != self.n_actions:
            raise ValueError(
                f"DQNAdvantageOracle: the agent has {self.n_actions} actions, the segments {segments.n_actions}"
            )
        n, length = segments.actions.shape
        obs = segments.observations[:, :-1].reshape(n * length, *segments.observation_shape)
        adv = self.advantages(obs)[np.arange(n * length), segments.actions.reshape(-1)].reshape(n, length)
        return np.where(segments.absorbing, 0.0, adv)

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = False,
    ) -> tuple[NDArray[Any], Any]:
        """The DQN's ``predict`` (SB3 contract)."""
        return self.model.predict(observation, state, episode_start, deterministic)

    @classmethod
    def load(cls, run_dir: str | os.PathLike[str], device: str = "auto") -> DQNAdvantageOracle:
        """Load an oracle saved by :func:`train_dqn_oracle` (``model.zip`` + ``config.json``).

        Only load folders you trust: SB3 model files may hold pickled Python objects.
        """
        from stable_baselines3 import DQN

        run_dir = Path(run_dir)
        config = _read_config(run_dir)
        model_path = run_dir / "model.zip"
        if not model_path.exists():
            raise ValueError(
                f"{run_dir}: config.json is there but model.zip is missing; delete the folder and retrain"
            )
        return cls(DQN.load(model_path, device=device), config)


def _read_config(run_dir: Path) -> dict[str, Any]:
    path = run_dir / "config.json"
    config = read_json(path)  # ValueError naming the file: unreadable, too large or deep, not JSON
    if not isinstance(config, dict) or config.get("format") != ORACLE_FORMAT:
        raise ValueError(f"{path}: not a DQN advantage oracle's config (expected format {ORACLE_FORMAT!r})")
    if config.get("format_version") != ORACLE_FORMAT_VERSION:
        raise ValueError(
            f"{path}: unsupported format_version {config.get('format_version')!r} (this version reads "
            f"{ORACLE_FORMAT_VERSION})"
        )
    return config


def train_dqn_oracle(
    env_id: str,
    run_dir: str | os.PathLike[str],
    *,
    seed: int = 0,
    total_timesteps: int | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    hyperparameters: Mapping[str, Any] | None = None,
    n_eval_episodes: int = 20,
    device: str = "auto",
    checkpoint: str = "best",
    n_checkpoints: int = 20,
) -> DQNAdvantageOracle:
    """Train an SB3 ``DQN`` on the env's true reward once, cache it in ``run_dir``, return the oracle.

    If ``run_dir/config.json`` exists and holds the same settings, the cached agent is loaded instead
    (no training); other settings raise. The folder gets ``model.zip`` (SB3 ``save``), ``config.json``
    (the settings, the greedy agent's mean and std return over ``n_eval_episodes`` evaluation
    episodes, training time, library versions) and SB3's ``progress.csv``; ``config.json`` is
    written last, so a killed run leaves no cache that looks complete.

    Args:
        env_id: a registered Gymnasium id (``gym.make(env_id, **env_kwargs)``), discrete actions.
        run_dir: the cache folder (created).
        seed: SB3's seed (it seeds Python's, NumPy's and torch's global generators, as SB3 does) and the
            evaluation env's.
        total_timesteps: training steps (default: the zoo's ``n_timesteps`` for known ids, else 100,000).
        env_kwargs: JSON-able keyword arguments of ``gym.make``.
        hyperparameters: ``DQN`` keyword arguments (default :data:`DQN_HYPERPARAMETERS` for known ids,
            else SB3's defaults); JSON-able.
        n_eval_episodes: evaluation episodes for the reported return (deterministic policy).
        device: torch device of the agent.
        checkpoint: ``"best"`` (default) keeps the parameters with the best mean greedy return among
            ``n_checkpoints`` evaluations during training (SB3's ``EvalCallback``, 5 episodes each, on
            an env seeded ``seed + 2``); ``"last"`` keeps DQN's last iterate, which can collapse (on
            CartPole-v1 with the zoo budget a last iterate scored 18.4 where the best checkpoint
            scored 500; see docs/peers.md).
        n_checkpoints: evaluations during training for ``checkpoint="best"``.

    Raises:
        ValueError: ``run_dir`` holds an oracle trained with other settings, or its files are damaged.
    """
    import gymnasium as gym
    import stable_baselines3
    import torch
    from stable_baselines3 import DQN
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.logger import configure

    run_dir = Path(run_dir)
    zoo = dict(DQN_HYPERPARAMETERS.get(env_id, {}))
    default_steps = int(zoo.pop("n_timesteps", 100_000))
    params = dict(zoo if hyperparameters is None else hyperparameters)
    settings = {
        "env_id": env_id,
        "env_kwargs": dict(env_kwargs or {}),
        "seed": int(seed),
        "total_timesteps": int(default_steps if total_timesteps is None else total_timesteps),
        "hyperparameters": params,
        "n_eval_episodes": int(n_eval_episodes),
        "checkpoint": checkpoint,
        "n_checkpoints": int(n_checkpoints),
    }
    if checkpoint not in ("best", "last"):
        raise ValueError(f"train_dqn_oracle: checkpoint must be 'best' or 'last', got {checkpoint!r}")
    if n_checkpoints < 1:
        raise ValueError(f"train_dqn_oracle: n_checkpoints must be >= 1, got {n_checkpoints}")
    try:
        settings = json.loads(json.dumps(settings, allow_nan=False))
    except (TypeError, ValueError) as e:
        raise ValueError(f"train_dqn_oracle: settings must be JSON-able ({e})") from None
    if (run_dir / "config.json").exists():
        cached = _read_config(run_dir)
        if cached.get("settings") != settings:
            old = cached.get("settings") or {}
            diff = sorted(k for k in set(old) | set(settings) if old.get(k) != settings.get(k))
            raise ValueError(
                f"{run_dir}: holds a DQN oracle trained with other settings (differing: {diff}); use another "
                "folder or delete this one"
            )
        return DQNAdvantageOracle.load(run_dir, device=device)
    run_dir.mkdir(parents=True, exist_ok=True)
    env = gym.make(env_id, **settings["env_kwargs"])
    start = time.perf_counter()
    model = DQN("MlpPolicy", env, seed=settings["seed"], device=device, verbose=0, **params)
    model.set_logger(configure(str(run_dir), ["csv"]))  # not SB3's default temp folder
    best_dir = run_dir / ".best.tmp"
    callback = None
    if checkpoint == "best":
        from stable_baselines3.common.callbacks import EvalCallback

        check_env = make_vec_env(
            env_id, n_envs=1, seed=settings["seed"] + 2, env_kwargs=settings["env_kwargs"]
        )
        callback = EvalCallback(
            check_env,
            n_eval_episodes=min(5, settings["n_eval_episodes"]),
            eval_freq=max(1, settings["total_timesteps"] // n_checkpoints),
            best_model_save_path=str(best_dir),
            deterministic=True,
            verbose=0,
        )
    model.learn(total_timesteps=settings["total_timesteps"], callback=callback)
    if callback is not None and (best_dir / "best_model.zip").exists():
        model = DQN.load(best_dir / "best_model.zip", env=env, device=device)
    shutil.rmtree(best_dir, ignore_errors=True)
    train_seconds = time.perf_counter() - start
    eval_env = make_vec_env(env_id, n_envs=1, seed=settings["seed"] + 1, env_kwargs=settings["env_kwargs"])
    returns, _ = evaluate_policy(
        model,
        eval_env,
        n_eval_episodes=settings["n_eval_episodes"],
        deterministic=True,
        return_episode_rewards=True,
    )
    mean, std = float(np.mean(returns)), float(np.std(returns))
    tmp = run_dir / ".model.tmp.zip"
    model.save(tmp)
    os.replace(tmp, run_dir / "model.zip")
    config = {
        "format": ORACLE_FORMAT,
        "format_version": ORACLE_FORMAT_VERSION,
        "settings": settings,
        "mean_return": float(mean),
        "std_return": float(std),
        "train_seconds": round(train_seconds, 3),
        "versions": {
            "stable_baselines3": stable_baselines3.__version__,
            "torch": torch.__version__,
            "gymnasium": gym.__version__,
        },
    }
    write_json(run_dir / "config.json", config)
    return DQNAdvantageOracle(model, config)
