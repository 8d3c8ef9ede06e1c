"""Segments from rollouts of any Gymnasium env (issue 10; thesis §2, SPEC §1).

The tabular :class:`rlhf.segments.Segments` need the MDP's arrays; the objects here need only an env
with ``Box`` or ``Discrete`` observations and ``Discrete`` actions, and any policy:

1. :func:`collect_trajectories` runs a policy (``None`` = uniformly random from ``rng``; anything with
   SB3's ``predict(observation, state, episode_start, deterministic)``: an SB3 model, a
   :class:`~rlhf.policies.TabularPolicy`, a greedy-Â* policy) in a ``gymnasium.Env`` or an SB3
   ``VecEnv`` and returns :class:`Trajectory` objects;
2. :func:`fragment` cuts ``n`` segments of ``L`` transitions from them (:class:`RolloutSegments`);
3. :func:`collect_pairs` makes segment pairs: **same start** (both segments start in the same state)
   where the env can be reset into a given state (:class:`StartStateEnv`), else random pairs.

A segment stores ``(obs, action, next_obs, terminated, info)`` per transition: ``observations
(N, L+1, ...)`` (``next_obs = observations[:, 1:]``), ``actions``, ``terminated``, the env's reward
``rewards`` and the declared numeric ``info`` entries (e.g. ``info["features"]``), and, where the env
reports one in ``info["state"]`` (:data:`STATE_KEY`), the tabular state of every step.

**Absorbing state** (SPEC §1). A segment that reaches a terminal state continues in the absorbing
state: those transitions have ``absorbing = True``, the terminal observation (and state) repeated,
zero reward and zero info arrays, ``terminated = False``, and a uniformly random action (drawn from
``rng``, as the tabular sampler's actions are). ``terminated[t]`` is True only for the transition that
enters the terminal state. Segments are never cut across an episode boundary: a truncated episode
(time limit, or the step budget) gives only windows that fit before its end.

On disk a :class:`RolloutSegments` or :class:`RolloutPreferences` is one ``.npz`` (``format_version``,
``allow_pickle=False``, validated on load, written atomically by :func:`rlhf.io.write_npz`).

Exact evaluation of a neural policy: :func:`project_policy` turns a ``predict``-able policy and the
observation of every tabular state (:class:`TabularObservations`, e.g. ``DeliveryEnv``) into an
``(S, A)`` table that :class:`rlhf.evaluation.PolicyEvaluator` scores (:func:`projected_scaled_return`).
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol, cast, runtime_checkable

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from rlhf.datasets import PreferenceDataset, check_labels
from rlhf.evaluation import PolicyEvaluator
from rlhf.io import ReadLimits, loads_json, read_npz, write_npz
from rlhf.planning import DEFAULT_GAMMA
from rlhf.segments import DEFAULT_SEGMENT_LENGTH, Segments
from rlhf.types import RewardMDP

__all__ = [
    "SEGMENTS_FORMAT_VERSION",
    "STATE_KEY",
    "Pairing",
    "PolicyPredictor",
    "RolloutPreferences",
    "RolloutSegments",
    "StartStateEnv",
    "TabularObservations",
    "Trajectory",
    "collect_pairs",
    "collect_trajectories",
    "fragment",
    "project_policy",
    "projected_scaled_return",
    "random_pairs",
    "same_start_segments",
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


# --------------------------------------------------------------------------- helpers


def _readonly(a: NDArray[Any]) -> NDArray[Any]:
    a = np.array(a, copy=True)
    a.flags.writeable = False
    return a


def _check_rng(rng: Any) -> np.random.Generator:
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
    return rng


def _json_object(metadata: Mapping[str, Any], where: str) -> dict[str, Any]:
    if not isinstance(metadata, Mapping):
        raise ValueError(
            f"{where}: metadata must be a mapping (a JSON object), got {type(metadata).__name__}"
        )
    try:
        out = json.loads(json.dumps(dict(metadata), allow_nan=False))
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: metadata must be JSON-serialisable ({e})") from None
    return out


def _spaces(env: Any) -> tuple[gym.spaces.Space[Any], int]:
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


def _obs_array(obs_space: gym.spaces.Space[Any], values: Any) -> NDArray[Any]:
    if isinstance(obs_space, gym.spaces.Discrete):
        return np.asarray(values, dtype=np.int64)
    return np.asarray(values, dtype=obs_space.dtype)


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


# --------------------------------------------------------------------------- trajectories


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
        object.__setattr__(self, "observations", _readonly(obs))
        object.__setattr__(self, "actions", _readonly(np.asarray(self.actions, dtype=np.int64)))
        object.__setattr__(self, "rewards", _readonly(np.asarray(self.rewards, dtype=np.float64)))
        if self.states is not None:
            if np.shape(self.states) != (t + 1,):
                raise ValueError(f"Trajectory: states must be ({t + 1},), got {np.shape(self.states)}")
            object.__setattr__(self, "states", _readonly(np.asarray(self.states, dtype=np.int64)))
        infos = {}
        for k, v in self.infos.items():
            arr = np.asarray(v, dtype=np.float64)
            if arr.ndim < 1 or arr.shape[0] != t:
                raise ValueError(f"Trajectory: info {k!r} must be (T={t}, ...), got {arr.shape}")
            infos[k] = _readonly(arr)
        object.__setattr__(self, "infos", infos)

    def __len__(self) -> int:
        return int(self.actions.shape[0])


class _InfoKeys:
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


class _Recorder:
    """The buffers of one env's running episode."""

    def __init__(self, keys: _InfoKeys, with_states: bool) -> None:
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
            _obs_array(obs_space, np.stack([np.asarray(o) for o in self.obs])),
            np.asarray(self.actions, dtype=np.int64),
            np.asarray(self.rewards, dtype=np.float64),
            bool(terminated),
            n_actions,
            np.asarray(self.states, dtype=np.int64) if self.with_states else None,
            {k: np.stack(v) for k, v in self.infos.items()},
        )


def _choose_actions(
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


def _is_vec_env(env: Any) -> bool:
    """An SB3 ``VecEnv`` (without importing SB3, and so torch, when nothing has)."""
    vec_env = sys.modules.get("stable_baselines3.common.vec_env")
    return vec_env is not None and isinstance(env, vec_env.VecEnv)


def _check_policy(policy: Any) -> None:
    if policy is not None and not isinstance(policy, PolicyPredictor):
        raise TypeError(
            "policy: expected None (uniformly random) or an object with SB3's "
            f"predict(observation, state, episode_start, deterministic), got {type(policy).__name__}"
        )


def _check_epsilon(epsilon: float) -> float:
    if not (isinstance(epsilon, (int, float, np.floating)) and 0.0 <= float(epsilon) <= 1.0):
        raise ValueError(f"epsilon: expected a probability in [0, 1], got {epsilon!r}")
    return float(epsilon)


def _check_count(name: str, n: Any, minimum: int = 1) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {n!r}")
    return int(n)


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
    rng = _check_rng(rng)
    _check_policy(policy)
    n_steps = _check_count("n_steps", n_steps)
    epsilon = _check_epsilon(epsilon)
    obs_space, n_actions = _spaces(env)
    vec = _is_vec_env(env)
    n_envs = int(env.num_envs) if vec else 1
    seed = int(rng.integers(2**31 - 1))
    if vec:
        env.seed(seed)
        obs = _obs_array(obs_space, env.reset())
        reset_infos = list(env.reset_infos)
    else:
        first_obs, first_info = env.reset(seed=seed)
        obs = _obs_array(obs_space, first_obs)[None]
        reset_infos = [first_info]
    with_states = STATE_KEY in reset_infos[0]
    keys = _InfoKeys(info_keys)
    recorders = [_Recorder(keys, with_states) for _ in range(n_envs)]
    for i, rec in enumerate(recorders):
        rec.start(obs[i], reset_infos[i], "reset")
    trajectories: list[Trajectory] = []
    state: Any = None
    episode_start = np.ones(n_envs, dtype=bool)
    steps = 0
    while steps < n_steps:
        actions, state = _choose_actions(
            policy, obs, n_actions, rng, deterministic, epsilon, state, episode_start
        )
        where = f"step {steps}"
        if vec:
            new_obs, rewards, dones, infos = env.step(actions)
            new_obs = _obs_array(obs_space, new_obs)
            for i, rec in enumerate(recorders):
                if dones[i]:
                    last = _obs_array(obs_space, infos[i]["terminal_observation"])
                    rec.step(actions[i], rewards[i], last, infos[i], where)
                    terminated = not infos[i].get("TimeLimit.truncated", False)
                    _append(trajectories, rec.finish(terminated, obs_space, n_actions))
                    rec.start(new_obs[i], env.reset_infos[i], where + " (reset)")
                else:
                    rec.step(actions[i], rewards[i], new_obs[i], infos[i], where)
            episode_start = np.asarray(dones, dtype=bool)
        else:
            o, reward, terminated, truncated, info = env.step(actions[0])
            o = _obs_array(obs_space, o)
            recorders[0].step(actions[0], float(reward), o, info, where)
            if terminated or truncated:
                _append(trajectories, recorders[0].finish(bool(terminated), obs_space, n_actions))
                o, info = env.reset()
                o = _obs_array(obs_space, o)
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


# --------------------------------------------------------------------------- segments


@dataclass(frozen=True, eq=False)
class RolloutSegments:
    """``N`` segments of ``L`` transitions cut from rollouts; arrays are read-only.

    Invariants (checked): once a transition has ``terminated`` (or is ``absorbing``), every later one
    is ``absorbing``; absorbing transitions have zero reward and info arrays, and keep the observation
    (and state) where it is. The first transition may already be absorbing (a segment that starts
    after termination).
    """

    observations: NDArray[Any]
    """``(N, L + 1, *obs_shape)``: o_0 … o_L (int64 indices for ``Discrete`` observations)."""
    actions: NDArray[np.int64]
    """``(N, L)``: a_0 … a_{L−1} in ``0 .. n_actions − 1``."""
    rewards: NDArray[np.float64]
    """``(N, L)``: the env's (true) reward of each transition; 0 where absorbing."""
    terminated: NDArray[np.bool_]
    """``(N, L)``: the transition entered a terminal state."""
    absorbing: NDArray[np.bool_]
    """``(N, L)``: the transition is from the absorbing state (after termination): the mask."""
    n_actions: int
    """Size of the ``Discrete`` action space."""
    states: NDArray[np.int64] | None = None
    """``(N, L + 1)``: tabular states (``info["state"]``), where the env reports them."""
    infos: Mapping[str, NDArray[np.float64]] = field(default_factory=dict)
    """Declared per-transition info arrays, each ``(N, L, ...)`` (e.g. ``"features"`` ``(N, L, K)``)."""
    metadata: Mapping[str, Any] = field(default_factory=dict)
    """JSON-able description (env id, policy, pairing, ...)."""

    def __post_init__(self) -> None:
        where = "RolloutSegments"
        obs = np.asarray(self.observations)
        act = np.asarray(self.actions)
        if act.ndim != 2 or act.shape[1] < 1:
            raise ValueError(f"{where}: actions must be (N, L) with L >= 1, got {act.shape}")
        n, length = act.shape
        if obs.ndim < 2 or obs.shape[:2] != (n, length + 1):
            raise ValueError(f"{where}: observations must be ({n}, {length + 1}, ...), got {obs.shape}")
        if obs.dtype == object or not (np.issubdtype(obs.dtype, np.number) or obs.dtype == np.bool_):
            raise ValueError(f"{where}: observations must be numeric, got dtype {obs.dtype}")
        n_actions = _check_count(f"{where}: n_actions", self.n_actions)
        if act.size and (not np.issubdtype(act.dtype, np.integer) or act.min() < 0 or act.max() >= n_actions):
            raise ValueError(f"{where}: actions must be integers in 0..{n_actions - 1}")
        arrays: dict[str, NDArray[Any]] = {}
        for name, dtype in (("rewards", np.float64), ("terminated", np.bool_), ("absorbing", np.bool_)):
            a = np.asarray(getattr(self, name))
            if a.shape != (n, length):
                raise ValueError(f"{where}: {name} must be ({n}, {length}), got {a.shape}")
            if dtype is np.bool_ and a.dtype != np.bool_:
                raise ValueError(f"{where}: {name} must be boolean, got dtype {a.dtype}")
            arrays[name] = a.astype(dtype)
        rewards, term, absorbing = arrays["rewards"], arrays["terminated"], arrays["absorbing"]
        if not np.all(np.isfinite(rewards)):
            raise ValueError(f"{where}: rewards contain NaN or infinite values")
        ended = np.zeros((n, length), dtype=bool)
        ended[:, 1:] = (term | absorbing)[:, :-1]
        if np.any(ended & ~absorbing):
            i, t = np.argwhere(ended & ~absorbing)[0]
            raise ValueError(
                f"{where}: segment {i} transition {t} follows a termination but is not marked absorbing"
            )
        if np.any(term & absorbing):
            raise ValueError(f"{where}: a transition cannot both terminate and be absorbing")
        if np.any(rewards[absorbing] != 0):
            raise ValueError(f"{where}: absorbing transitions must have zero reward")
        if length and n and not np.array_equal(obs[:, 1:][absorbing], obs[:, :-1][absorbing]):
            raise ValueError(f"{where}: absorbing transitions must keep the observation unchanged")
        object.__setattr__(self, "n_actions", n_actions)
        object.__setattr__(self, "observations", _readonly(obs))
        object.__setattr__(self, "actions", _readonly(act.astype(np.int64)))
        for name, a in arrays.items():
            object.__setattr__(self, name, _readonly(a))
        if self.states is not None:
            st = np.asarray(self.states)
            if st.shape != (n, length + 1) or (st.size and not np.issubdtype(st.dtype, np.integer)):
                raise ValueError(
                    f"{where}: states must be ({n}, {length + 1}) integers, got {st.dtype} {st.shape}"
                )
            if st.size and st.min() < 0:
                raise ValueError(f"{where}: states must be non-negative, found {st.min()}")
            if np.any(st[:, 1:][absorbing] != st[:, :-1][absorbing]):
                raise ValueError(f"{where}: absorbing transitions must stay in their (terminal) state")
            object.__setattr__(self, "states", _readonly(st.astype(np.int64)))
        infos = {}
        for k, v in dict(self.infos).items():
            if not isinstance(k, str) or not k.isidentifier():
                raise ValueError(f"{where}: info names must be identifiers, got {k!r}")
            a = np.asarray(v)
            if a.shape[:2] != (n, length) or not (np.issubdtype(a.dtype, np.number) or a.dtype == np.bool_):
                raise ValueError(
                    f"{where}: info {k!r} must be numeric ({n}, {length}, ...), got {a.dtype} {a.shape}"
                )
            a = a.astype(np.float64)
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{where}: info {k!r} contains NaN or infinite values")
            if np.any(a[absorbing] != 0):
                raise ValueError(f"{where}: info {k!r} must be zero on absorbing transitions")
            infos[k] = _readonly(a)
        object.__setattr__(self, "infos", infos)
        object.__setattr__(self, "metadata", _json_object(self.metadata, where))

    # ----------------------------------------------------------------- basics
    def __len__(self) -> int:
        return int(self.actions.shape[0])

    @property
    def length(self) -> int:
        """L, transitions per segment."""
        return int(self.actions.shape[1])

    @property
    def observation_shape(self) -> tuple[int, ...]:
        return tuple(int(d) for d in self.observations.shape[2:])

    @property
    def next_observations(self) -> NDArray[Any]:
        """``(N, L, *obs_shape)``: o_1 … o_L."""
        return self.observations[:, 1:]

    def has_absorbing(self) -> NDArray[np.bool_]:
        """``(N,)``: the segment has at least one absorbing-state transition (thesis §7.3)."""
        return np.asarray(self.absorbing.any(axis=1))

    def returns(self) -> NDArray[np.float64]:
        """``(N,)``: the partial return Σ_t r_t of each segment under the env's reward (Eq. 2)."""
        return np.asarray(self.rewards.sum(axis=1))

    def __repr__(self) -> str:
        return (
            f"RolloutSegments(n={len(self)}, L={self.length}, obs_shape={self.observation_shape}, "
            f"n_actions={self.n_actions}, states={self.states is not None}, infos={sorted(self.infos)})"
        )

    def __getitem__(
        self, index: slice | Sequence[int] | NDArray[np.integer] | NDArray[np.bool_]
    ) -> RolloutSegments:
        idx: Any = index if isinstance(index, slice) else np.asarray(index)
        if not isinstance(idx, slice) and idx.size == 0:
            idx = idx.astype(np.int64)
        return RolloutSegments(
            self.observations[idx],
            self.actions[idx],
            self.rewards[idx],
            self.terminated[idx],
            self.absorbing[idx],
            self.n_actions,
            None if self.states is None else self.states[idx],
            {k: v[idx] for k, v in self.infos.items()},
            self.metadata,
        )

    @staticmethod
    def concatenate(
        parts: Sequence[RolloutSegments], metadata: Mapping[str, Any] | None = None
    ) -> RolloutSegments:
        """Join segment batches of one env (same L, observation shape, actions, infos and states)."""
        parts = list(parts)
        if not parts:
            raise ValueError("concatenate: need at least one batch")
        p0 = parts[0]
        for p in parts[1:]:
            if (p.length, p.observation_shape, p.n_actions, sorted(p.infos), p.states is None) != (
                p0.length,
                p0.observation_shape,
                p0.n_actions,
                sorted(p0.infos),
                p0.states is None,
            ):
                raise ValueError("concatenate: batches differ in L, observations, actions, infos or states")
        return RolloutSegments(
            np.concatenate([p.observations for p in parts]),
            np.concatenate([p.actions for p in parts]),
            np.concatenate([p.rewards for p in parts]),
            np.concatenate([p.terminated for p in parts]),
            np.concatenate([p.absorbing for p in parts]),
            p0.n_actions,
            None if p0.states is None else np.concatenate([p.states for p in parts]),  # type: ignore[misc]
            {k: np.concatenate([p.infos[k] for p in parts]) for k in p0.infos},
            p0.metadata if metadata is None else metadata,
        )

    # ----------------------------------------------------------------- tabular
    def to_segments(self) -> Segments:
        """The tabular :class:`rlhf.segments.Segments` (states and actions) for the tabular learners.

        Absorbing transitions map to the tabular absorbing semantics exactly: they start in the
        terminal state, which the MDP arrays give a zero-feature self-loop.

        Raises:
            ValueError: if the env reported no tabular state (``info["state"]``).
        """
        if self.states is None:
            raise ValueError(
                f"to_segments: these segments have no tabular states (the env's info has no {STATE_KEY!r})"
            )
        return Segments(self.states, self.actions)

    # ----------------------------------------------------------------- disk
    def _arrays(self, prefix: str = "") -> dict[str, NDArray[Any]]:
        out: dict[str, NDArray[Any]] = {
            f"{prefix}observations": self.observations,
            f"{prefix}actions": self.actions,
            f"{prefix}rewards": self.rewards,
            f"{prefix}terminated": self.terminated,
            f"{prefix}absorbing": self.absorbing,
            f"{prefix}n_actions": np.array(self.n_actions, dtype=np.int64),
            f"{prefix}metadata": np.array([json.dumps(dict(self.metadata), sort_keys=True)]),
        }
        if self.states is not None:
            out[f"{prefix}states"] = self.states
        for k, v in self.infos.items():
            out[f"{prefix}info_{k}"] = v
        return out

    @classmethod
    def _from_arrays(
        cls, arrays: Mapping[str, NDArray[Any]], path: Path, prefix: str = ""
    ) -> RolloutSegments:
        required = ("observations", "actions", "rewards", "terminated", "absorbing", "n_actions", "metadata")
        missing = [prefix + k for k in required if prefix + k not in arrays]
        if missing:
            raise ValueError(f"{path}: not rollout segments, missing keys {missing}")
        n_actions = arrays[prefix + "n_actions"]
        if n_actions.shape != () or not np.issubdtype(n_actions.dtype, np.integer):
            raise ValueError(f"{path}: {prefix}n_actions must be an integer scalar")
        metadata = _metadata_from(arrays[prefix + "metadata"], path)
        infos = {k[len(prefix) + 5 :]: v for k, v in arrays.items() if k.startswith(prefix + "info_")}
        try:
            return cls(
                arrays[prefix + "observations"],
                arrays[prefix + "actions"],
                arrays[prefix + "rewards"],
                arrays[prefix + "terminated"],
                arrays[prefix + "absorbing"],
                int(n_actions),
                arrays.get(prefix + "states"),
                infos,
                metadata,
            )
        except (ValueError, TypeError) as e:
            raise ValueError(f"{path}: {e}") from None

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write to ``path`` (``.npz``, atomically, no pickles)."""
        write_npz(
            path,
            format_version=np.array(SEGMENTS_FORMAT_VERSION, dtype=np.int64),
            kind=np.array(["segments"]),
            **self._arrays(),
        )

    @classmethod
    def load(cls, path: str | os.PathLike[str], max_bytes: int = MAX_NPZ_BYTES) -> RolloutSegments:
        """Read segments written by :meth:`save` (``allow_pickle=False``, every array validated).

        Raises:
            ValueError: naming the file and the problem (not an ``.npz``, corrupt, pickled objects, an
                array header that does not match its data, more than ``max_bytes`` uncompressed, missing
                keys, unknown ``format_version``, broken invariants).
            FileNotFoundError: if ``path`` does not exist.
        """
        path = Path(path)
        arrays = _load_versioned(path, "segments", max_bytes)
        return cls._from_arrays(arrays, path)


def _metadata_from(arr: NDArray[Any], path: Path) -> dict[str, Any]:
    if arr.shape != (1,) or arr.dtype.kind != "U":
        raise ValueError(f"{path}: metadata must be one JSON string, got {arr.dtype} {arr.shape}")
    meta = loads_json(str(arr[0]), f"{path}: metadata")
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: metadata must be a JSON object, got {type(meta).__name__}")
    return meta


def _read_npz(path: Path, max_bytes: int) -> dict[str, NDArray[Any]]:
    """Every array of a rollout ``.npz``, read as a hostile file (:func:`rlhf.io.read_npz`) with
    ``max_bytes`` bounding the arrays together (and so each of them)."""
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    limits = ReadLimits(max_array_bytes=max_bytes, max_total_bytes=max_bytes, max_members=MAX_NPZ_MEMBERS)
    return read_npz(path, limits=limits)


def _load_versioned(path: Path, kind: str, max_bytes: int) -> dict[str, NDArray[Any]]:
    arrays = _read_npz(path, max_bytes)
    for key in ("format_version", "kind"):
        if key not in arrays:
            raise ValueError(f"{path}: not a rollout file of this package, missing key {key!r}")
    version, stored = arrays["format_version"], arrays["kind"]
    if version.shape != () or not np.issubdtype(version.dtype, np.integer):
        raise ValueError(
            f"{path}: format_version must be an integer scalar, got {version.dtype} {version.shape}"
        )
    if int(version) != SEGMENTS_FORMAT_VERSION:
        raise ValueError(
            f"{path}: unsupported format_version {int(version)} (this version reads {SEGMENTS_FORMAT_VERSION})"
        )
    if stored.shape != (1,) or stored.dtype.kind != "U" or str(stored[0]) != kind:
        raise ValueError(f"{path}: holds {stored!r}, expected {kind!r}")
    return arrays


# --------------------------------------------------------------------------- fragmenter


def _windows(traj: Trajectory, length: int, include_absorbing: bool) -> int:
    """Number of window starts ``t0``: ``[0, T − L]``, plus ``(T − L, T − 1]`` (padded) if terminated."""
    t = len(traj)
    full = max(t - length + 1, 0)
    if traj.terminated and include_absorbing:
        return t  # every t0 in [0, T − 1]: at least one real transition
    return full


def fragment(
    trajectories: Sequence[Trajectory],
    n: int,
    rng: np.random.Generator,
    *,
    length: int = DEFAULT_SEGMENT_LENGTH,
    include_absorbing: bool = True,
    metadata: Mapping[str, Any] | None = None,
) -> RolloutSegments:
    """Cut ``n`` segments of ``length`` transitions, each window drawn uniformly (with replacement) from
    all the windows the trajectories have.

    A window starts at a real transition of an episode. In a terminated episode it may run past the end
    (``include_absorbing=True``): the rest is absorbing-state transitions (see the module docstring).
    In a truncated (or unfinished) episode it must fit before the end.

    Args:
        trajectories: from :func:`collect_trajectories` (one env: same spaces and info arrays).
        n: number of segments.
        rng: window choice and the random actions of absorbing transitions.
        length: L.
        include_absorbing: allow windows that run past a termination.
        metadata: stored with the segments.

    Raises:
        ValueError: if no trajectory has a window of this length.
    """
    rng = _check_rng(rng)
    n = _check_count("n", n, minimum=0)
    length = _check_count("length", length)
    trajs = list(trajectories)
    if not trajs or not all(isinstance(t, Trajectory) for t in trajs):
        raise ValueError("fragment: expected a non-empty sequence of Trajectory objects")
    t0 = trajs[0]
    for t in trajs[1:]:
        if (t.observations.shape[1:], t.n_actions, sorted(t.infos), t.states is None) != (
            t0.observations.shape[1:],
            t0.n_actions,
            sorted(t0.infos),
            t0.states is None,
        ):
            raise ValueError("fragment: trajectories differ in observation shape, actions, infos or states")
    counts = np.array([_windows(t, length, include_absorbing) for t in trajs], dtype=np.int64)
    if counts.sum() == 0:
        longest = max(len(t) for t in trajs)
        raise ValueError(
            f"fragment: no window of {length} transitions (longest episode {longest} steps, none of them "
            "terminated early enough to pad); collect more steps or shorten the segments"
        )
    pick = rng.integers(0, counts.sum(), size=n)
    ends = np.cumsum(counts)
    which = np.searchsorted(ends, pick, side="right")
    start = pick - (ends[which] - counts[which])
    meta = {"length": length, "include_absorbing": bool(include_absorbing), **(metadata or {})}
    return _cut(trajs, which, start, length, rng, meta)


def _cut(
    trajs: Sequence[Trajectory],
    which: NDArray[np.int64],
    start: NDArray[np.int64],
    length: int,
    rng: np.random.Generator,
    metadata: Mapping[str, Any],
) -> RolloutSegments:
    """Segments ``trajs[which[i]]`` from step ``start[i]``, in one gather over the joined trajectories."""
    t0 = trajs[0]
    n = which.shape[0]
    lengths = np.array([len(t) for t in trajs], dtype=np.int64)
    obs_off = np.concatenate([[0], np.cumsum(lengths + 1)])[:-1]
    act_off = np.concatenate([[0], np.cumsum(lengths)])[:-1]
    t_len = lengths[which][:, None]
    steps = start[:, None] + np.arange(length)[None, :]  # (n, L): step index inside the trajectory
    real = steps < t_len
    step_idx = act_off[which][:, None] + np.minimum(steps, t_len - 1)
    obs_idx = obs_off[which][:, None] + np.minimum(start[:, None] + np.arange(length + 1)[None, :], t_len)
    all_act = np.concatenate([t.actions for t in trajs])
    all_rew = np.concatenate([t.rewards for t in trajs])
    ended = np.array([t.terminated for t in trajs])
    actions = np.where(real, all_act[step_idx], rng.integers(0, t0.n_actions, size=(n, length)))
    rewards = np.where(real, all_rew[step_idx], 0.0)
    terminated = real & (steps == t_len - 1) & ended[which][:, None]
    states = None
    if t0.states is not None:
        states = np.concatenate([t.states for t in trajs])[obs_idx]  # type: ignore[misc]
    infos = {}
    for k in t0.infos:
        vals = np.concatenate([t.infos[k] for t in trajs])[step_idx]
        infos[k] = np.where(real.reshape(*real.shape, *([1] * (vals.ndim - 2))), vals, 0.0)
    observations = np.concatenate([t.observations for t in trajs])[obs_idx]
    return RolloutSegments(
        observations, actions, rewards, terminated, ~real, t0.n_actions, states, infos, metadata
    )


# --------------------------------------------------------------------------- pairs


def random_pairs(
    n_segments: int, n_pairs: int, rng: np.random.Generator
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """``n_pairs`` index pairs ``(i, j)``, ``i ≠ j``, uniform over ordered pairs of ``n_segments``."""
    rng = _check_rng(rng)
    n_segments = _check_count("n_segments", n_segments, minimum=2)
    n_pairs = _check_count("n_pairs", n_pairs, minimum=0)
    i = rng.integers(0, n_segments, size=n_pairs)
    j = (i + rng.integers(1, n_segments, size=n_pairs)) % n_segments
    return i.astype(np.int64), j.astype(np.int64)


def same_start_segments(
    env: gym.Env[Any, Any],
    policy: PolicyPredictor | None,
    first: RolloutSegments,
    rng: np.random.Generator,
    *,
    deterministic: bool = True,
    epsilon: float = 0.0,
) -> RolloutSegments:
    """For each segment of ``first``, a new segment of the same length from the same start state.

    The env is reset into ``first.states[i, 0]`` (:class:`StartStateEnv`) and ``policy`` runs
    ``L`` steps (padded with absorbing transitions after a termination, as :func:`fragment` does).

    Raises:
        ValueError: if ``env`` is not a ``gymnasium.Env`` whose ``unwrapped`` is a
            :class:`StartStateEnv`, if ``first`` has no states, or an episode is truncated within L steps.
    """
    rng = _check_rng(rng)
    _check_policy(policy)
    epsilon = _check_epsilon(epsilon)
    if _is_vec_env(env) or not isinstance(env, gym.Env) or not isinstance(env.unwrapped, StartStateEnv):
        raise ValueError(
            "same-start pairs need a gymnasium.Env whose unwrapped env has start_state_options(state) "
            f"(e.g. DeliveryEnv), got {type(env).__name__}; use pairing='random'"
        )
    if first.states is None:
        raise ValueError("same-start pairs need segments with tabular states (info['state'])")
    obs_space, n_actions = _spaces(env)
    if n_actions != first.n_actions:
        raise ValueError(f"same-start pairs: env has {n_actions} actions, the segments {first.n_actions}")
    length = first.length
    if len(first) == 0:
        return first
    keys = _InfoKeys(tuple(first.infos))
    env.reset(seed=int(rng.integers(2**31 - 1)))
    trajs: list[Trajectory] = []
    for i, s0 in enumerate(first.states[:, 0]):
        rec = _Recorder(keys, True)
        o, info = env.reset(options=env.unwrapped.start_state_options(int(s0)))
        rec.start(_obs_array(obs_space, o), info, f"reset to state {s0}")
        terminated = truncated = False
        state: Any = None
        episode_start = np.ones(1, dtype=bool)
        for t in range(length):
            obs = _obs_array(obs_space, rec.obs[-1])[None]
            actions, state = _choose_actions(
                policy, obs, n_actions, rng, deterministic, epsilon, state, episode_start
            )
            episode_start = np.zeros(1, dtype=bool)
            o, reward, terminated, truncated, info = env.step(actions[0])
            rec.step(actions[0], float(reward), _obs_array(obs_space, o), info, f"pair {i} step {t}")
            if terminated:
                break
            if truncated:
                raise ValueError(
                    f"same-start pairs: the episode from state {s0} was truncated after {t + 1} steps, "
                    f"before the segment's {length}; raise the env's time limit"
                )
        traj = rec.finish(bool(terminated), obs_space, n_actions)
        assert traj is not None
        trajs.append(traj)
    zeros = np.zeros(len(trajs), dtype=np.int64)
    return _cut(trajs, np.arange(len(trajs)), zeros, length, rng, first.metadata)


def _resolve_pairing(env: Any, pairing: str) -> str:
    if pairing not in PAIRINGS:
        raise ValueError(f"pairing: expected one of {PAIRINGS}, got {pairing!r}")
    can = isinstance(env, gym.Env) and isinstance(env.unwrapped, StartStateEnv)
    if pairing == "auto":
        return "same_start" if can else "random"
    return pairing


def collect_pairs(
    env: Any,
    policy: PolicyPredictor | None,
    n_pairs: int,
    rng: np.random.Generator,
    *,
    length: int = DEFAULT_SEGMENT_LENGTH,
    pairing: Pairing = "auto",
    n_steps: int | None = None,
    deterministic: bool = True,
    epsilon: float = 0.0,
    include_absorbing: bool = True,
    info_keys: Sequence[str] | None = None,
    metadata: Mapping[str, Any] | None = None,
) -> tuple[RolloutSegments, RolloutSegments]:
    """``n_pairs`` segment pairs from rollouts of ``policy`` in ``env`` (unlabelled).

    The first segments are cut by :func:`fragment` from :func:`collect_trajectories`. The second ones:

    * ``pairing="same_start"``: a fresh rollout of ``policy`` from each first segment's start state
      (:func:`same_start_segments`; the env must be a :class:`StartStateEnv`, e.g. ``DeliveryEnv``);
    * ``pairing="random"``: other fragments of the same rollouts (:func:`random_pairs`, never the
      segment itself);
    * ``pairing="auto"`` (default): ``"same_start"`` where the env allows it, else ``"random"``; the
      pairing used is in both batches' ``metadata["pairing"]``.

    A deterministic policy in a deterministic env repeats itself from the same start: give same-start
    pairs some ``epsilon`` (or a random policy) or every pair is two copies of one segment.

    Args:
        env, policy, rng, deterministic, epsilon, info_keys: as :func:`collect_trajectories`.
        n_pairs: number of pairs.
        length: L.
        pairing: see above.
        n_steps: env steps to collect (default ``max(2 · n_pairs, 1) · length``, at least 1000).
        include_absorbing: as :func:`fragment`.
        metadata: stored in both batches (with ``pairing`` and ``length``).

    Returns:
        ``(first, second)``, each ``n_pairs`` segments.
    """
    rng = _check_rng(rng)
    n_pairs = _check_count("n_pairs", n_pairs, minimum=0)
    length = _check_count("length", length)
    used = _resolve_pairing(env, pairing)
    steps = n_steps if n_steps is not None else max(1000, max(2 * n_pairs, 1) * length)
    trajs = collect_trajectories(
        env, policy, steps, rng, deterministic=deterministic, epsilon=epsilon, info_keys=info_keys
    )
    meta = {**(metadata or {}), "pairing": used}
    if used == "same_start":
        first = fragment(
            trajs, n_pairs, rng, length=length, include_absorbing=include_absorbing, metadata=meta
        )
        second = same_start_segments(env, policy, first, rng, deterministic=deterministic, epsilon=epsilon)
        return first, second
    pool = fragment(
        trajs, 2 * n_pairs, rng, length=length, include_absorbing=include_absorbing, metadata=meta
    )
    i, j = random_pairs(len(pool), n_pairs, rng) if n_pairs else (np.zeros(0, np.int64),) * 2
    return pool[i], pool[j]


# --------------------------------------------------------------------------- preferences


@dataclass(frozen=True, eq=False)
class RolloutPreferences:
    """``N`` labelled pairs of rollout segments: ``labels = P(first ≻ second)`` in ``[0, 1]``.

    The rollout counterpart of :class:`rlhf.datasets.PreferenceDataset` (same label convention: 1 =
    first preferred, 0 = second, 0.5 = "same"); :meth:`to_preference_dataset` gives that one where the
    env has tabular states. Skipped pairs (a teacher's NaN labels) are not stored: use
    :func:`rlhf.teachers.label_pairs`, which drops them and counts them in the metadata.
    """

    first: RolloutSegments
    second: RolloutSegments
    labels: NDArray[np.float64]
    """``(N,)``: P(first ≻ second)."""
    metadata: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        where = "RolloutPreferences"
        if not isinstance(self.first, RolloutSegments) or not isinstance(self.second, RolloutSegments):
            raise ValueError(f"{where}: first and second must be RolloutSegments")
        a, b = self.first, self.second
        if len(a) != len(b):
            raise ValueError(f"{where}: first has {len(a)} segments but second has {len(b)}")
        if (a.length, a.observation_shape, a.n_actions) != (b.length, b.observation_shape, b.n_actions):
            raise ValueError(f"{where}: first and second differ in L, observation shape or actions")
        labels = check_labels(self.labels, f"{where} labels")
        if labels.shape != (len(a),):
            raise ValueError(f"{where}: expected {len(a)} labels (one per pair), got {labels.shape[0]}")
        object.__setattr__(self, "labels", _readonly(labels))
        object.__setattr__(self, "metadata", _json_object(self.metadata, where))

    def __len__(self) -> int:
        return len(self.first)

    @property
    def length(self) -> int:
        return self.first.length

    def __repr__(self) -> str:
        return f"RolloutPreferences(n={len(self)}, L={self.length}, metadata={dict(self.metadata)!r})"

    def subset(
        self, index: slice | Sequence[int] | NDArray[np.integer] | NDArray[np.bool_]
    ) -> RolloutPreferences:
        idx: Any = index if isinstance(index, slice) else np.asarray(index)
        return RolloutPreferences(self.first[idx], self.second[idx], self.labels[idx], self.metadata)

    def to_preference_dataset(self) -> PreferenceDataset:
        """The tabular :class:`rlhf.datasets.PreferenceDataset` (needs tabular states)."""
        return PreferenceDataset(
            self.first.to_segments(), self.second.to_segments(), self.labels, dict(self.metadata)
        )

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write to ``path`` (``.npz``, atomically, no pickles)."""
        write_npz(
            path,
            format_version=np.array(SEGMENTS_FORMAT_VERSION, dtype=np.int64),
            kind=np.array(["preferences"]),
            labels=self.labels,
            metadata=np.array([json.dumps(dict(self.metadata), sort_keys=True)]),
            **self.first._arrays("first_"),
            **self.second._arrays("second_"),
        )

    @classmethod
    def load(cls, path: str | os.PathLike[str], max_bytes: int = MAX_NPZ_BYTES) -> RolloutPreferences:
        """Read preferences written by :meth:`save`; errors as :meth:`RolloutSegments.load`."""
        path = Path(path)
        arrays = _load_versioned(path, "preferences", max_bytes)
        for key in ("labels", "metadata"):
            if key not in arrays:
                raise ValueError(f"{path}: not rollout preferences, missing key {key!r}")
        first = RolloutSegments._from_arrays(arrays, path, "first_")
        second = RolloutSegments._from_arrays(arrays, path, "second_")
        try:
            return cls(first, second, arrays["labels"], _metadata_from(arrays["metadata"], path))
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None


# --------------------------------------------------------------------------- exact evaluation


def project_policy(
    policy: PolicyPredictor,
    observations: NDArray[Any] | TabularObservations,
    n_actions: int,
    *,
    n_states: int | None = None,
    batch_size: int = 4096,
) -> NDArray[np.float64]:
    """The ``(S, A)`` one-hot table of ``policy``'s deterministic action in every tabular state.

    Args:
        policy: anything with SB3's ``predict`` (called with ``deterministic=True`` on batches).
        observations: ``(S, *obs_shape)``, the observation of each state, or an env (``unwrapped``)
            with ``state_observations(states)`` (:class:`TabularObservations`; read in batches, so
            a large ``"board_image"`` board never builds all ``S`` observations at once).
        n_actions: ``A``.
        n_states: ``S`` (required with an env; ignored with an array).
        batch_size: states per ``predict`` call.

    Returns:
        ``(S, A)`` action probabilities (one-hot rows), ready for :class:`rlhf.evaluation.PolicyEvaluator`.
    """
    _check_policy(policy)
    n_actions = _check_count("n_actions", n_actions)
    batch_size = _check_count("batch_size", batch_size)
    if isinstance(observations, TabularObservations):
        if n_states is None:
            raise ValueError("project_policy: pass n_states with an env (its number of tabular states)")

        def read(idx: NDArray[np.int64]) -> NDArray[Any]:
            return observations.state_observations(idx)  # type: ignore[union-attr]
    else:
        table = np.asarray(observations)
        if table.ndim < 1:
            raise ValueError(f"project_policy: expected (S, ...) observations, got shape {table.shape}")
        n_states = table.shape[0]

        def read(idx: NDArray[np.int64]) -> NDArray[Any]:
            return table[idx]

    out = np.zeros((n_states, n_actions))
    for lo in range(0, n_states, batch_size):
        idx = np.arange(lo, min(lo + batch_size, n_states))
        actions, _ = policy.predict(read(idx), deterministic=True)
        actions = np.asarray(actions).reshape(-1)
        if actions.shape != idx.shape or not np.issubdtype(actions.dtype, np.integer):
            raise ValueError(
                f"policy.predict: expected {idx.size} integer actions, got {np.asarray(actions)!r}"
            )
        if actions.min() < 0 or actions.max() >= n_actions:
            raise ValueError(f"policy.predict: action outside 0..{n_actions - 1}")
        out[idx, actions] = 1.0
    return out


def projected_scaled_return(
    policy: PolicyPredictor,
    env: gym.Env[Any, Any] | Any,
    *,
    gamma: float = DEFAULT_GAMMA,
    evaluator: PolicyEvaluator | None = None,
) -> float:
    """Scaled return (SPEC §5) of ``policy`` projected onto the tabular states of ``env``, evaluated
    exactly under the true reward.

    Args:
        policy: anything with SB3's ``predict``.
        env: an env whose ``unwrapped`` gives ``state_observations`` (:class:`TabularObservations`) and
            the arrays :meth:`rlhf.evaluation.PolicyEvaluator.from_mdp` reads (``DeliveryEnv`` does).
        gamma: evaluation discount.
        evaluator: a cached evaluator of the same MDP (saves one value iteration per call).
    """
    base = env.unwrapped
    if not isinstance(base, TabularObservations):
        raise ValueError(
            f"projected_scaled_return: {type(base).__name__} gives no state_observations(), so the policy "
            "cannot be projected onto tabular states"
        )
    ev = evaluator if evaluator is not None else PolicyEvaluator.from_mdp(cast("RewardMDP", base), gamma)
    table = project_policy(policy, base, ev.n_actions, n_states=ev.n_states)
    return float(ev.scaled_return(table))
