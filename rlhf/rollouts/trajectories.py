"""Episodes of any Gymnasium env (or SB3 ``VecEnv``) under any policy: :func:`collect_trajectories`."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from rlhf.arrays import readonly
from rlhf.rollouts.base import (
    DEFAULT_INFO_KEYS,
    STATE_KEY,
    PolicyPredictor,
    check_count,
    check_epsilon,
    check_policy,
    check_rng,
    env_spaces,
    is_vec_env,
    obs_array,
)

__all__ = ["EpisodeRecorder", "InfoKeys", "Trajectory", "choose_actions", "collect_trajectories"]


def _info_value(info: Mapping[str, Any], key: str, where: str) -> NDArray[np.float64]:
    try:
        value = np.asarray(info[key], dtype=np.float64)
    except KeyError:
        raise ValueError(f"{where}: info has no {key!r} entry, which the first step had") from None
    except (TypeError, ValueError):
        raise ValueError(f"{where}: info[{key!r}] is not numeric ({info[key]!r})") from None
    return value


def _state_value(info: Mapping[str, Any], where: str) -> int:
    try:
        s = info[STATE_KEY]
    except KeyError:
        raise ValueError(f"{where}: info has no {STATE_KEY!r} entry, which the reset info had") from None
    arr = np.asarray(s)
    if arr.shape != () or not np.issubdtype(arr.dtype, np.integer) or int(arr) < 0:
        raise ValueError(f"{where}: info[{STATE_KEY!r}] must be a non-negative integer, got {s!r}")
    return int(arr)


@dataclass(frozen=True, eq=False)
class Trajectory:
    """One episode (or the part of it that was run) of ``T`` transitions; arrays are read-only."""

    observations: NDArray[Any]
    """``(T + 1, *obs_shape)``: o_0 … o_T (int64 indices for a ``Discrete`` space)."""
    actions: NDArray[np.int64]
    """``(T,)``."""
    rewards: NDArray[np.float64]
    """``(T,)``: the env's reward of each step."""
    terminated: bool
    """The last transition entered a terminal state (else the episode was truncated or cut)."""
    n_actions: int
    """Size of the ``Discrete`` action space."""
    states: NDArray[np.int64] | None = None
    """``(T + 1,)`` tabular states from ``info["state"]``, where the env reports them."""
    infos: Mapping[str, NDArray[np.float64]] = field(default_factory=dict)
    """Declared per-step info arrays, each ``(T, ...)``."""

    def __post_init__(self) -> None:
        obs = np.asarray(self.observations)
        t = np.asarray(self.actions).shape[0] if np.ndim(self.actions) == 1 else -1
        if t < 0 or obs.ndim < 1 or obs.shape[0] != t + 1 or np.shape(self.rewards) != (t,):
            raise ValueError(
                f"Trajectory: expected observations (T+1, ...), actions (T,), rewards (T,); got "
                f"{obs.shape}, {np.shape(self.actions)}, {np.shape(self.rewards)}"
            )
        object.__setattr__(self, "observations", readonly(obs))
        object.__setattr__(self, "actions", readonly(np.asarray(self.actions, dtype=np.int64)))
        object.__setattr__(self, "rewards", readonly(np.asarray(self.rewards, dtype=np.float64)))
        if self.states is not None:
            if np.shape(self.states) != (t + 1,):
                raise ValueError(f"Trajectory: states must be ({t + 1},), got {np.shape(self.states)}")
            object.__setattr__(self, "states", readonly(np.asarray(self.states, dtype=np.int64)))
        infos = {}
        for k, v in self.infos.items():
            arr = np.asarray(v, dtype=np.float64)
            if arr.ndim < 1 or arr.shape[0] != t:
                raise ValueError(f"Trajectory: info {k!r} must be (T={t}, ...), got {arr.shape}")
            infos[k] = readonly(arr)
        object.__setattr__(self, "infos", infos)

    def __len__(self) -> int:
        return int(self.actions.shape[0])


class InfoKeys:
    """Which per-step info entries to record: given, or the defaults the first step's info has."""

    def __init__(self, keys: Sequence[str] | None) -> None:
        if keys is not None:
            keys = tuple(keys)
            if STATE_KEY in keys:
                raise ValueError(
                    f"info_keys: {STATE_KEY!r} is recorded as the tabular state, not as an info array"
                )
        self.keys: tuple[str, ...] | None = keys

    def resolve(self, info: Mapping[str, Any]) -> tuple[str, ...]:
        if self.keys is None:
            self.keys = tuple(k for k in DEFAULT_INFO_KEYS if k in info)
        return self.keys


class EpisodeRecorder:
    """The buffers of one env's running episode."""

    def __init__(self, keys: InfoKeys, with_states: bool) -> None:
        self.keys = keys
        self.with_states = with_states
        self.start(None, {}, "")

    def start(self, obs: Any, info: Mapping[str, Any], where: str) -> None:
        self.obs: list[Any] = [obs]
        self.actions: list[int] = []
        self.rewards: list[float] = []
        self.states: list[int] = []
        self.infos: dict[str, list[NDArray[np.float64]]] = {}
        if self.with_states and obs is not None:
            self.states.append(_state_value(info, where))

    def step(self, action: int, reward: float, obs: Any, info: Mapping[str, Any], where: str) -> None:
        self.actions.append(int(action))
        self.rewards.append(float(reward))
        self.obs.append(obs)
        if self.with_states:
            self.states.append(_state_value(info, where))
        for k in self.keys.resolve(info):
            self.infos.setdefault(k, []).append(_info_value(info, k, where))

    def finish(self, terminated: bool, obs_space: gym.spaces.Space[Any], n_actions: int) -> Trajectory | None:
        if not self.actions:
            return None
        for k, vals in self.infos.items():
            shapes = {v.shape for v in vals}
            if len(shapes) > 1:
                raise ValueError(f"info[{k!r}]: changes shape between steps ({sorted(shapes)})")
        return Trajectory(
            obs_array(obs_space, np.stack([np.asarray(o) for o in self.obs])),
            np.asarray(self.actions, dtype=np.int64),
            np.asarray(self.rewards, dtype=np.float64),
            bool(terminated),
            n_actions,
            np.asarray(self.states, dtype=np.int64) if self.with_states else None,
            {k: np.stack(v) for k, v in self.infos.items()},
        )


def choose_actions(
    policy: PolicyPredictor | None,
    obs: NDArray[Any],
    n_actions: int,
    rng: np.random.Generator,
    deterministic: bool,
    epsilon: float,
    state: Any,
    episode_start: NDArray[np.bool_],
) -> tuple[NDArray[np.int64], Any]:
    """Actions for a batch of observations ``(n, ...)``; each replaced by a uniform one with prob. ε."""
    n = obs.shape[0]
    actions: NDArray[np.int64]
    if policy is None:
        actions = np.asarray(rng.integers(0, n_actions, size=n), dtype=np.int64)
    else:
        out, state = policy.predict(
            obs, state=state, episode_start=episode_start, deterministic=deterministic
        )
        actions = np.asarray(out).reshape(-1)
        if actions.shape != (n,) or not np.issubdtype(actions.dtype, np.integer):
            raise ValueError(
                f"policy.predict: expected {n} integer action(s) for {n} observation(s), got {np.asarray(out)!r}"
            )
        if actions.min() < 0 or actions.max() >= n_actions:
            raise ValueError(f"policy.predict: action outside 0..{n_actions - 1}: {actions!r}")
    if epsilon > 0:
        explore = rng.random(n) < epsilon
        actions = np.where(explore, rng.integers(0, n_actions, size=n), actions)
    return actions.astype(np.int64), state


def collect_trajectories(
    env: Any,
    policy: PolicyPredictor | None,
    n_steps: int,
    rng: np.random.Generator,
    *,
    deterministic: bool = True,
    epsilon: float = 0.0,
    info_keys: Sequence[str] | None = None,
) -> list[Trajectory]:
    """Run ``policy`` for ``n_steps`` env steps in all and return the episodes.

    Args:
        env: a ``gymnasium.Env`` or an SB3 ``VecEnv`` (its sub-envs step in lockstep; one step counts
            ``num_envs``); ``Box``/``Discrete`` observations, ``Discrete`` actions.
        policy: ``None`` for uniformly random actions from ``rng``, or anything with SB3's ``predict``
            (called on a batch of observations; recurrent state and ``episode_start`` are passed on).
        n_steps: env steps in all.
        rng: the only source of randomness here: the env's first ``reset(seed=...)`` (a VecEnv's
            ``seed``), random and ε actions. An SB3 model's own sampling (``deterministic=False``)
            draws from torch's global generator: prefer ``deterministic=True`` with ``epsilon``.
        deterministic: passed to ``predict``.
        epsilon: probability of replacing each action by a uniformly random one (ε-greedy exploration).
        info_keys: per-step ``info`` entries to record as float arrays (default: those of
            :data:`DEFAULT_INFO_KEYS` that the first step's info has). The tabular state
            ``info["state"]`` is recorded whenever the reset info has it.

    Returns:
        The episodes in the order they ended, then the ones still running (marked not terminated).
    """
    rng = check_rng(rng)
    check_policy(policy)
    n_steps = check_count("n_steps", n_steps)
    epsilon = check_epsilon(epsilon)
    obs_space, n_actions = env_spaces(env)
    vec = is_vec_env(env)
    n_envs = int(env.num_envs) if vec else 1
    seed = int(rng.integers(2**31 - 1))
    if vec:
        env.seed(seed)
        obs = obs_array(obs_space, env.reset())
        reset_infos = list(env.reset_infos)
    else:
        first_obs, first_info = env.reset(seed=seed)
        obs = obs_array(obs_space, first_obs)[None]
        reset_infos = [first_info]
    with_states = STATE_KEY in reset_infos[0]
    keys = InfoKeys(info_keys)
    recorders = [EpisodeRecorder(keys, with_states) for _ in range(n_envs)]
    for i, rec in enumerate(recorders):
        rec.start(obs[i], reset_infos[i], "reset")
    trajectories: list[Trajectory] = []
    state: Any = None
    episode_start = np.ones(n_envs, dtype=bool)
    steps = 0
    while steps < n_steps:
        actions, state = choose_actions(
            policy, obs, n_actions, rng, deterministic, epsilon, state, episode_start
        )
        where = f"step {steps}"
        if vec:
            new_obs, rewards, dones, infos = env.step(actions)
            new_obs = obs_array(obs_space, new_obs)
            for i, rec in enumerate(recorders):
                if dones[i]:
                    last = obs_array(obs_space, infos[i]["terminal_observation"])
                    rec.step(actions[i], rewards[i], last, infos[i], where)
                    terminated = not infos[i].get("TimeLimit.truncated", False)
                    _append(trajectories, rec.finish(terminated, obs_space, n_actions))
                    rec.start(new_obs[i], env.reset_infos[i], where + " (reset)")
                else:
                    rec.step(actions[i], rewards[i], new_obs[i], infos[i], where)
            episode_start = np.asarray(dones, dtype=bool)
        else:
            o, reward, terminated, truncated, info = env.step(actions[0])
            o = obs_array(obs_space, o)
            recorders[0].step(actions[0], float(reward), o, info, where)
            if terminated or truncated:
                _append(trajectories, recorders[0].finish(bool(terminated), obs_space, n_actions))
                o, info = env.reset()
                o = obs_array(obs_space, o)
                recorders[0].start(o, info, where + " (reset)")
            new_obs = o[None]
            episode_start = np.array([bool(terminated or truncated)])
        obs = new_obs
        steps += n_envs
    for rec in recorders:
        _append(trajectories, rec.finish(False, obs_space, n_actions))
    return trajectories


def _append(out: list[Trajectory], traj: Trajectory | None) -> None:
    if traj is not None:
        out.append(traj)
