"""Replace an environment's reward by a learned one (thesis §7, SPEC §4).

A learned reward is one of two things, and :class:`LearnedRewardWrapper` takes either:

* a :class:`RewardTable` — ``r(s, a)`` read from an ``(S, A)`` table: a tabular r̂, a learned Â* used as a
  reward, or the shifted Â*;
* a :class:`LinearFeatureReward` — ``r(s, a, s') = φ(s, a, s')ᵀ w`` with ``φ`` from ``info["features"]``
  (a linear r̂, e.g. :class:`rlhf.learners.RegretLearner`'s).

The constructors name the uses: :meth:`LearnedRewardWrapper.tabular_reward` (r̂ tabular),
:meth:`~LearnedRewardWrapper.linear_reward` (r̂ linear), :meth:`~LearnedRewardWrapper.advantage_as_reward`
(Â* taken as a reward — what prior work does when it mistakes a learned optimal advantage for a
reward, thesis §7) and :meth:`~LearnedRewardWrapper.shifted_advantage` (``Â*(s, a) − max_a' Â*(s, a')``,
:func:`shift_advantage`: the same greedy policy as Â*, and ``max_a = 0`` in every state, the condition
of Theorem 7.1 / Corollary 7.1 under which RL on it is policy-invariant).

The wrapper is a plain :class:`gymnasium.Wrapper`, so it works on its own, under SB3's
``DummyVecEnv``/``SubprocVecEnv`` and inside ``make_vec_env(..., wrapper_class=...)``. The env's own
reward is kept in ``info["original_reward"]`` and the reward handed to the agent in
``info["learned_reward"]``. The wrapper tracks the current state itself (from the observations that
``reset``/``step`` return), so it needs nothing from the wrapped env but ``Discrete`` observations
(a state index; one-hot ``(S,)`` observations are accepted too) and, for a linear reward,
``info["features"]``.

**Any env, any reward function** (issue 10). :class:`LearnedRewardVecEnv` (an SB3 ``VecEnvWrapper``)
and :class:`RewardFunctionWrapper` (a ``gymnasium.Wrapper``) take any :class:`RewardFunction`
``(obs, actions, next_obs, dones) -> rewards (n,)`` (batched, as imitation's ``RewardFn``), e.g.
:class:`ActionValueReward` over a neural learner (r̂, Â*, or the shifted Â* with ``shift=True``) or
:class:`ScoreModelReward` over a torch score model with action heads. The true reward is kept in
``info["original_reward"]``; ``normalize=True`` divides the learned reward by its running standard
deviation (no mean is subtracted: in episodic tasks a constant offset changes the optimal policy).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol, SupportsFloat, cast, runtime_checkable

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from rlhf.arrays import readonly
from rlhf.policies import check_table

__all__ = [
    "ActionValueReward",
    "ActionValues",
    "LearnedReward",
    "LearnedRewardVecEnv",
    "LearnedRewardWrapper",
    "LinearFeatureReward",
    "RewardFunction",
    "RewardFunctionWrapper",
    "RewardTable",
    "ScoreModelReward",
    "shift_advantage",
]


def shift_advantage(table: NDArray[np.float64]) -> NDArray[np.float64]:
    """``Â*(s, a) − max_a' Â*(s, a')`` ``(S, A)``: the max over actions is 0 in every state (thesis §7.3).

    The argmax (hence the greedy policy) is unchanged.

    Args:
        table: ``(S, A)`` learned advantage (or any table).

    Raises:
        ValueError: if ``table`` is not a finite ``(S, A)`` array.
    """
    arr = check_table("table", table)
    shifted: NDArray[np.float64] = arr - arr.max(axis=1, keepdims=True)
    return shifted


@dataclass(frozen=True, eq=False)
class RewardTable:
    """``r(s, a) = table[s, a]`` for an ``(S, A)`` table (read-only)."""

    table: NDArray[np.float64]

    def __post_init__(self) -> None:
        object.__setattr__(self, "table", readonly(check_table("table", self.table)))

    def __call__(self, state: int, action: int, info: Mapping[str, Any]) -> float:
        return float(self.table[state, action])


@dataclass(frozen=True, eq=False)
class LinearFeatureReward:
    """``r(s, a, s') = φ(s, a, s')ᵀ w`` with ``φ = info["features"]`` and weights ``(K,)`` (read-only)."""

    weights: NDArray[np.float64]

    def __post_init__(self) -> None:
        w = np.array(self.weights, dtype=np.float64)
        if w.ndim != 1 or w.size == 0 or not np.all(np.isfinite(w)):
            raise ValueError(f"weights: expected a finite (K,) vector, got shape {w.shape}")
        object.__setattr__(self, "weights", readonly(w))

    def __call__(self, state: int, action: int, info: Mapping[str, Any]) -> float:
        if "features" not in info:
            raise KeyError("LinearFeatureReward needs info['features'] from the env's step()")
        phi = np.asarray(info["features"], dtype=np.float64)
        if phi.shape != self.weights.shape:
            raise ValueError(f"info['features']: expected shape {self.weights.shape}, got {phi.shape}")
        return float(phi @ self.weights)


LearnedReward = RewardTable | LinearFeatureReward
"""What :class:`LearnedRewardWrapper` hands the agent."""


class LearnedRewardWrapper(gym.Wrapper[Any, Any, Any, Any]):
    """Hand the agent a learned reward instead of the environment's.

    Prefer the constructors :meth:`tabular_reward`, :meth:`linear_reward`, :meth:`advantage_as_reward` and
    :meth:`shifted_advantage`, which say what the reward is.

    Args:
        env: an env with ``Discrete(S)`` observations (or one-hot ``Box(S)``) and ``Discrete(A)`` actions.
        reward: a :class:`RewardTable` (shape ``(S, A)``) or a :class:`LinearFeatureReward`.

    Raises:
        ValueError: spaces that do not match the table, or a non-``Discrete`` action space.
        TypeError: ``reward`` of another type.
    """

    def __init__(self, env: gym.Env[Any, Any], reward: LearnedReward) -> None:
        super().__init__(env)
        if not isinstance(reward, (RewardTable, LinearFeatureReward)):
            raise TypeError(
                f"reward: expected a RewardTable or a LinearFeatureReward, got {type(reward).__name__}"
            )
        if not isinstance(env.action_space, gym.spaces.Discrete):
            raise ValueError(f"env: expected a Discrete action space, got {env.action_space}")
        self.n_states = _n_states(env.observation_space)
        if isinstance(reward, RewardTable):
            expected = (self.n_states, int(env.action_space.n))
            if reward.table.shape != expected:
                raise ValueError(
                    f"table: expected shape {expected} (observation × action spaces), got {reward.table.shape}"
                )
        self.reward = reward
        self._state: int | None = None

    # ------------------------------------------------------------------ constructors
    @classmethod
    def tabular_reward(cls, env: gym.Env[Any, Any], table: NDArray[np.float64]) -> LearnedRewardWrapper:
        """Reward ``r̂(s, a)`` from a learned ``(S, A)`` table."""
        return cls(env, RewardTable(table))

    @classmethod
    def linear_reward(cls, env: gym.Env[Any, Any], weights: NDArray[np.float64]) -> LearnedRewardWrapper:
        """Reward ``φ(s, a, s')ᵀ w`` from ``info["features"]`` and learned weights ``(K,)``."""
        return cls(env, LinearFeatureReward(weights))

    @classmethod
    def advantage_as_reward(
        cls, env: gym.Env[Any, Any], advantage: NDArray[np.float64]
    ) -> LearnedRewardWrapper:
        """Reward ``Â*(s, a)``: a learned optimal advantage mistaken for a reward (thesis §7)."""
        return cls(env, RewardTable(advantage))

    @classmethod
    def shifted_advantage(
        cls, env: gym.Env[Any, Any], advantage: NDArray[np.float64]
    ) -> LearnedRewardWrapper:
        """Reward ``Â*(s, a) − max_a' Â*(s, a')`` (Corollary 7.1's max-0 condition enforced)."""
        return cls(env, RewardTable(shift_advantage(advantage)))

    # ------------------------------------------------------------------ gym API
    @property
    def table(self) -> NDArray[np.float64] | None:
        """``(S, A)`` the reward the agent gets, or None for a linear-feature reward."""
        return self.reward.table if isinstance(self.reward, RewardTable) else None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._state = self._state_of(obs)
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._state is None:
            raise RuntimeError("LearnedRewardWrapper: call reset() before step()")
        state = self._state
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info)
        learned = self.reward(state, int(action), info)
        info["original_reward"] = float(reward)
        info["learned_reward"] = learned
        self._state = self._state_of(obs)
        return obs, learned, terminated, truncated, info

    def _state_of(self, obs: Any) -> int:
        arr = np.asarray(obs)
        if arr.ndim == 0:
            s = int(arr)
        elif arr.shape == (self.n_states,):
            s = int(np.argmax(arr))
        elif arr.size == 1:
            s = int(arr.reshape(()))
        else:
            raise ValueError(
                f"LearnedRewardWrapper: expected a state index or a one-hot ({self.n_states},) observation, "
                f"got shape {arr.shape}"
            )
        if not 0 <= s < self.n_states:
            raise ValueError(f"LearnedRewardWrapper: observation {s} outside [0, {self.n_states})")
        return s


def _n_states(space: gym.Space[Any]) -> int:
    if isinstance(space, gym.spaces.Discrete):
        return int(space.n)
    if isinstance(space, (gym.spaces.Box, gym.spaces.MultiBinary)) and len(space.shape) == 1:
        return int(space.shape[0])
    raise ValueError(f"env: expected a Discrete (or one-hot Box) observation space, got {space}")


# --------------------------------------------------------------------------- any env, any reward function


@runtime_checkable
class RewardFunction(Protocol):
    """``(observations (n, ...), actions (n,), next_observations (n, ...), dones (n,)) -> rewards (n,)``."""

    def __call__(
        self, observations: Any, actions: Any, next_observations: Any, dones: Any
    ) -> NDArray[np.float64]: ...


@runtime_checkable
class ActionValues(Protocol):
    """Per-action values of raw observations (the neural learners: r̂(o, ·) or Â*(o, ·))."""

    def action_values(self, observations: Any) -> NDArray[np.float64]:
        """``(n, A)`` for observations ``(n, *obs_shape)``."""
        ...


def _taken(values: NDArray[np.float64], actions: Any, shift: bool) -> NDArray[np.float64]:
    act = np.asarray(actions).reshape(-1).astype(np.int64)
    if values.ndim != 2 or values.shape[0] != act.shape[0]:
        raise ValueError(f"reward: expected ({act.shape[0]}, A) action values, got {values.shape}")
    out = values[np.arange(act.shape[0]), act]
    if shift:
        out = out - values.max(axis=1)
    return np.asarray(out, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class ActionValueReward:
    """``r(o, a) = f(o, a)``, or ``f(o, a) − max_a' f(o, a')`` with ``shift=True`` (the shifted Â*:
    max 0 in every state, the same greedy policy; Corollary 7.1).

    Args:
        model: anything with ``action_values(observations) -> (n, A)`` (:class:`ActionValues`).
        shift: subtract the per-observation maximum.
    """

    model: ActionValues
    shift: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.model, ActionValues):
            raise TypeError(f"model: expected action_values(observations), got {type(self.model).__name__}")

    def __call__(
        self, observations: Any, actions: Any, next_observations: Any, dones: Any
    ) -> NDArray[np.float64]:
        return _taken(np.asarray(self.model.action_values(observations)), actions, self.shift)


class ScoreModelReward:
    """``r(o, a) = g(o, a)`` of a torch score model with action heads (``action_scores``), on observations
    flattened to float vectors (a ``Discrete`` observation space: one-hot).

    Args:
        model: e.g. an :class:`rlhf.models.MLPScore` or a ``BellmanRegretScore`` (its r̂).
        observation_space: the env's observation space.
        shift: subtract ``max_a' g(o, a')``.
    """

    def __init__(self, model: Any, observation_space: gym.Space[Any], shift: bool = False) -> None:
        from rlhf.models.neural import ActionHeads
        from rlhf.models.rollout_batch import ObservationEncoder

        if not isinstance(model, ActionHeads):
            raise TypeError(f"model: expected a score model with action_scores, got {type(model).__name__}")
        self.model, self.shift = model, bool(shift)
        self.encoder = ObservationEncoder.from_space(observation_space)

    def action_values(self, observations: Any) -> NDArray[np.float64]:
        import torch

        params = list(self.model.parameters()) if isinstance(self.model, torch.nn.Module) else []
        device = params[0].device if params else torch.device("cpu")
        with torch.no_grad():
            out = self.model.action_scores(self.encoder.tensor(observations, device))
        return np.asarray(out.to(torch.float64).cpu().numpy())

    def __call__(
        self, observations: Any, actions: Any, next_observations: Any, dones: Any
    ) -> NDArray[np.float64]:
        return _taken(self.action_values(observations), actions, self.shift)


class _RewardScale:
    """Running standard deviation of the learned reward (SB3's ``RunningMeanStd``)."""

    def __init__(self, enabled: bool, epsilon: float = 1e-8) -> None:
        from stable_baselines3.common.running_mean_std import RunningMeanStd

        self.enabled, self.epsilon = enabled, epsilon
        self.stats = RunningMeanStd(shape=())

    def __call__(self, rewards: NDArray[np.float64]) -> NDArray[np.float64]:
        if not self.enabled:
            return rewards
        self.stats.update(rewards)
        return np.asarray(rewards / np.sqrt(self.stats.var + self.epsilon), dtype=np.float64)


def _check_reward_fn(reward_fn: Any) -> RewardFunction:
    if isinstance(reward_fn, ActionValues) and not callable(reward_fn):
        return ActionValueReward(reward_fn)
    if not callable(reward_fn):
        raise TypeError(
            f"reward_fn: expected a RewardFunction or action_values(), got {type(reward_fn).__name__}"
        )
    return reward_fn  # type: ignore[no-any-return]


class RewardFunctionWrapper(gym.Wrapper[Any, Any, Any, Any]):
    """A ``gymnasium.Wrapper`` whose reward is ``reward_fn(o, a, o', terminated)`` (one transition).

    Args:
        env: any env.
        reward_fn: a :class:`RewardFunction` (or an object with ``action_values``: its r(o, a)).
        normalize: divide by the running standard deviation of the learned reward.
    """

    def __init__(self, env: gym.Env[Any, Any], reward_fn: Any, normalize: bool = False) -> None:
        super().__init__(env)
        self.reward_fn = _check_reward_fn(reward_fn)
        self._scale = _RewardScale(normalize)
        self._obs: Any = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs = obs
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._obs is None:
            raise RuntimeError("RewardFunctionWrapper: call reset() before step()")
        obs, reward, terminated, truncated, info = self.env.step(action)
        raw = self.reward_fn(
            np.asarray(self._obs)[None], np.asarray([action]), np.asarray(obs)[None], np.asarray([terminated])
        )
        learned = float(self._scale(np.asarray(raw, dtype=np.float64).reshape(1))[0])
        info = {**info, "original_reward": float(reward), "learned_reward": learned}
        self._obs = obs
        return obs, learned, terminated, truncated, info


class LearnedRewardVecEnv(VecEnvWrapper):
    """An SB3 ``VecEnvWrapper`` whose rewards are ``reward_fn(obs, actions, next_obs, dones)`` (batched).

    ``next_obs`` of an episode that ended is its ``info["terminal_observation"]`` (the VecEnv has
    already reset it). The true reward is kept in ``info["original_reward"]``; a ``Monitor`` inside
    the VecEnv still reports true episode returns in ``info["episode"]``.

    Args:
        venv: an SB3 ``VecEnv`` with array observations.
        reward_fn: a :class:`RewardFunction` (or an object with ``action_values``).
        normalize: divide by the running standard deviation of the learned reward.
    """

    def __init__(self, venv: VecEnv, reward_fn: Any, normalize: bool = False) -> None:
        super().__init__(venv)
        self.reward_fn = _check_reward_fn(reward_fn)
        self._scale = _RewardScale(normalize)
        self._obs: NDArray[Any] | None = None
        self._actions: NDArray[Any] | None = None

    def reset(self) -> NDArray[Any]:
        obs = self.venv.reset()
        if not isinstance(obs, np.ndarray):
            raise ValueError("LearnedRewardVecEnv: expected array observations (not a Dict space)")
        self._obs = obs
        return obs

    def step_async(self, actions: NDArray[Any]) -> None:
        self._actions = np.asarray(actions)
        self.venv.step_async(actions)

    def step_wait(self) -> tuple[NDArray[Any], NDArray[np.float64], NDArray[Any], list[dict[Any, Any]]]:
        if self._obs is None or self._actions is None:
            raise RuntimeError("LearnedRewardVecEnv: call reset() before step()")
        obs_any, rewards, dones, infos = self.venv.step_wait()
        obs = cast("NDArray[Any]", obs_any)
        next_obs = np.array(obs, copy=True)
        for i, done in enumerate(dones):
            if done and "terminal_observation" in infos[i]:
                next_obs[i] = infos[i]["terminal_observation"]
        raw = np.asarray(self.reward_fn(self._obs, self._actions, next_obs, dones), dtype=np.float64)
        if raw.shape != (self.num_envs,):
            raise ValueError(f"reward_fn: expected ({self.num_envs},) rewards, got {raw.shape}")
        learned = self._scale(raw)
        for i in range(self.num_envs):
            infos[i]["original_reward"] = float(rewards[i])
            infos[i]["learned_reward"] = float(learned[i])
        self._obs = obs
        return obs, learned, dones, infos
