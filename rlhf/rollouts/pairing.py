"""Segment pairs: same start state where the env allows it, else random pairs (:func:`collect_pairs`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from rlhf.rollouts.base import (
    PAIRINGS,
    Pairing,
    PolicyPredictor,
    StartStateEnv,
    check_count,
    check_epsilon,
    check_policy,
    check_rng,
    env_spaces,
    is_vec_env,
    obs_array,
)
from rlhf.rollouts.fragmenter import cut_segments, fragment
from rlhf.rollouts.store import RolloutSegments
from rlhf.rollouts.trajectories import (
    EpisodeRecorder,
    InfoKeys,
    Trajectory,
    choose_actions,
    collect_trajectories,
)
from rlhf.segments import DEFAULT_SEGMENT_LENGTH

__all__ = ["collect_pairs", "random_pairs", "same_start_segments"]


def random_pairs(
    n_segments: int, n_pairs: int, rng: np.random.Generator
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """``n_pairs`` index pairs ``(i, j)``, ``i ≠ j``, uniform over ordered pairs of ``n_segments``."""
    rng = check_rng(rng)
    n_segments = check_count("n_segments", n_segments, minimum=2)
    n_pairs = check_count("n_pairs", n_pairs, minimum=0)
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
    rng = check_rng(rng)
    check_policy(policy)
    epsilon = check_epsilon(epsilon)
    if is_vec_env(env) or not isinstance(env, gym.Env) or not isinstance(env.unwrapped, StartStateEnv):
        raise ValueError(
            "same-start pairs need a gymnasium.Env whose unwrapped env has start_state_options(state) "
            f"(e.g. DeliveryEnv), got {type(env).__name__}; use pairing='random'"
        )
    if first.states is None:
        raise ValueError("same-start pairs need segments with tabular states (info['state'])")
    obs_space, n_actions = env_spaces(env)
    if n_actions != first.n_actions:
        raise ValueError(f"same-start pairs: env has {n_actions} actions, the segments {first.n_actions}")
    length = first.length
    if len(first) == 0:
        return first
    keys = InfoKeys(tuple(first.infos))
    env.reset(seed=int(rng.integers(2**31 - 1)))
    trajs: list[Trajectory] = []
    for i, s0 in enumerate(first.states[:, 0]):
        rec = EpisodeRecorder(keys, True)
        o, info = env.reset(options=env.unwrapped.start_state_options(int(s0)))
        rec.start(obs_array(obs_space, o), info, f"reset to state {s0}")
        terminated = truncated = False
        state: Any = None
        episode_start = np.ones(1, dtype=bool)
        for t in range(length):
            obs = obs_array(obs_space, rec.obs[-1])[None]
            actions, state = choose_actions(
                policy, obs, n_actions, rng, deterministic, epsilon, state, episode_start
            )
            episode_start = np.zeros(1, dtype=bool)
            o, reward, terminated, truncated, info = env.step(actions[0])
            rec.step(actions[0], float(reward), obs_array(obs_space, o), info, f"pair {i} step {t}")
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
    return cut_segments(trajs, np.arange(len(trajs)), zeros, length, rng, first.metadata)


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
    rng = check_rng(rng)
    n_pairs = check_count("n_pairs", n_pairs, minimum=0)
    length = check_count("length", length)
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
