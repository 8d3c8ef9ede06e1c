"""The rollout layer's constants, the env and policy contracts (Protocols) and the argument checks."""

from __future__ import annotations

import json
import sys
from collections.abc import Mapping
from typing import Any, Literal, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

__all__ = [
    "DEFAULT_INFO_KEYS",
    "MAX_NPZ_BYTES",
    "MAX_NPZ_MEMBERS",
    "PAIRINGS",
    "SEGMENTS_FORMAT_VERSION",
    "STATE_KEY",
    "Pairing",
    "PolicyPredictor",
    "StartStateEnv",
    "TabularObservations",
    "check_count",
    "check_epsilon",
    "check_policy",
    "check_rng",
    "env_spaces",
    "is_vec_env",
    "json_object",
    "obs_array",
]

SEGMENTS_FORMAT_VERSION = 1
"""Version of the ``.npz`` layouts of :class:`RolloutSegments` and :class:`RolloutPreferences`."""
STATE_KEY = "state"
"""The ``info`` key under which an env reports its tabular state index (reset and step infos)."""
DEFAULT_INFO_KEYS: tuple[str, ...] = ("features",)
"""Per-step ``info`` entries recorded when present (the reward features φ of the delivery domain)."""
MAX_NPZ_BYTES = 8 << 30
"""Largest total uncompressed size :meth:`RolloutSegments.load` accepts (8 GiB)."""
MAX_NPZ_MEMBERS = 1024
"""Most arrays in one rollout ``.npz`` (each declared ``info`` entry adds one per segment set)."""

Pairing = Literal["auto", "same_start", "random"]
PAIRINGS: tuple[str, ...] = ("auto", "same_start", "random")


# --------------------------------------------------------------------------- protocols


@runtime_checkable
class PolicyPredictor(Protocol):
    """SB3's policy contract (``stable_baselines3.common.type_aliases.PolicyPredictor``)."""

    def predict(
        self,
        observation: Any,
        state: tuple[NDArray[Any], ...] | None = None,
        episode_start: NDArray[Any] | None = None,
        deterministic: bool = False,
    ) -> tuple[NDArray[Any], tuple[NDArray[Any], ...] | None]: ...


@runtime_checkable
class StartStateEnv(Protocol):
    """An env (``env.unwrapped``) that can start an episode in a given tabular state.

    ``reset(options=env.start_state_options(s))`` starts in state ``s``, and ``info["state"]``
    (:data:`STATE_KEY`) reports the state on reset and step. ``DeliveryEnv`` is one.
    """

    def start_state_options(self, state: int) -> dict[str, Any]: ...


@runtime_checkable
class TabularObservations(Protocol):
    """An env (``env.unwrapped``) that gives the observation of any tabular state, ``(n, *obs_shape)``."""

    def state_observations(self, states: NDArray[np.integer] | None = None) -> NDArray[Any]: ...


def check_rng(rng: Any) -> np.random.Generator:
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
    return rng


def json_object(metadata: Mapping[str, Any], where: str) -> dict[str, Any]:
    if not isinstance(metadata, Mapping):
        raise ValueError(
            f"{where}: metadata must be a mapping (a JSON object), got {type(metadata).__name__}"
        )
    try:
        out: dict[str, Any] = json.loads(json.dumps(dict(metadata), allow_nan=False))
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: metadata must be JSON-serialisable ({e})") from None
    return out


def env_spaces(env: Any) -> tuple[gym.spaces.Space[Any], int]:
    obs_space, act_space = env.observation_space, env.action_space
    if not isinstance(act_space, gym.spaces.Discrete) or int(act_space.start) != 0:
        raise ValueError(
            f"action space: segments from rollouts need Discrete(n) actions starting at 0, got {act_space}"
            " (continuous actions: imitation's preference comparisons handle those with partial return)"
        )
    if isinstance(obs_space, gym.spaces.Discrete):
        if int(obs_space.start) != 0:
            raise ValueError(f"observation space: expected Discrete(n) starting at 0, got {obs_space}")
    elif not isinstance(obs_space, gym.spaces.Box):
        raise ValueError(
            f"observation space: expected Box or Discrete, got {type(obs_space).__name__} "
            "(flatten Dict/Tuple observations with gymnasium.wrappers.FlattenObservation)"
        )
    return obs_space, int(act_space.n)


def obs_array(obs_space: gym.spaces.Space[Any], values: Any) -> NDArray[Any]:
    if isinstance(obs_space, gym.spaces.Discrete):
        return np.asarray(values, dtype=np.int64)
    return np.asarray(values, dtype=obs_space.dtype)


def is_vec_env(env: Any) -> bool:
    """An SB3 ``VecEnv`` (without importing SB3, and so torch, when nothing has)."""
    vec_env = sys.modules.get("stable_baselines3.common.vec_env")
    return vec_env is not None and isinstance(env, vec_env.VecEnv)


def check_policy(policy: Any) -> None:
    if policy is not None and not isinstance(policy, PolicyPredictor):
        raise TypeError(
            "policy: expected None (uniformly random) or an object with SB3's "
            f"predict(observation, state, episode_start, deterministic), got {type(policy).__name__}"
        )


def check_epsilon(epsilon: float) -> float:
    if not (isinstance(epsilon, (int, float, np.floating)) and 0.0 <= float(epsilon) <= 1.0):
        raise ValueError(f"epsilon: expected a probability in [0, 1], got {epsilon!r}")
    return float(epsilon)


def check_count(name: str, n: Any, minimum: int = 1) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {n!r}")
    return int(n)
