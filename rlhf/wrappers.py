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
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from rlhf.arrays import readonly
from rlhf.policies import check_table

__all__ = ["LearnedReward", "LearnedRewardWrapper", "LinearFeatureReward", "RewardTable", "shift_advantage"]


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
