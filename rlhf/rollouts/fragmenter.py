"""The fragmenter: segments of ``L`` transitions cut from trajectories (:func:`fragment`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rlhf.rollouts.base import check_count, check_rng
from rlhf.rollouts.store import RolloutSegments
from rlhf.rollouts.trajectories import Trajectory
from rlhf.segments import DEFAULT_SEGMENT_LENGTH

__all__ = ["cut_segments", "fragment"]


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
    rng = check_rng(rng)
    n = check_count("n", n, minimum=0)
    length = check_count("length", length)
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
    return cut_segments(trajs, which, start, length, rng, meta)


def cut_segments(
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
        states = np.concatenate([t.states for t in trajs])[obs_idx]
    infos = {}
    for k in t0.infos:
        vals = np.concatenate([t.infos[k] for t in trajs])[step_idx]
        infos[k] = np.where(real.reshape(*real.shape, *([1] * (vals.ndim - 2))), vals, 0.0)
    observations = np.concatenate([t.observations for t in trajs])[obs_idx]
    return RolloutSegments(
        observations, actions, rewards, terminated, ~real, t0.n_actions, states, infos, metadata
    )
