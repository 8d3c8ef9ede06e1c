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

Modules: :mod:`~rlhf.rollouts.base` (constants, the env and policy Protocols, argument checks),
:mod:`~rlhf.rollouts.trajectories` (running a policy), :mod:`~rlhf.rollouts.store` (the validated
segment and preference batches and their ``.npz`` files), :mod:`~rlhf.rollouts.fragmenter`
(cutting segments), :mod:`~rlhf.rollouts.pairing` (pairs), :mod:`~rlhf.rollouts.projection` (exact
evaluation). Every public name is importable from ``rlhf.rollouts``.
"""

from __future__ import annotations

from rlhf.rollouts.base import (
    DEFAULT_INFO_KEYS,
    MAX_NPZ_BYTES,
    MAX_NPZ_MEMBERS,
    PAIRINGS,
    SEGMENTS_FORMAT_VERSION,
    STATE_KEY,
    Pairing,
    PolicyPredictor,
    StartStateEnv,
    TabularObservations,
)
from rlhf.rollouts.fragmenter import fragment
from rlhf.rollouts.pairing import collect_pairs, random_pairs, same_start_segments
from rlhf.rollouts.projection import project_policy, projected_scaled_return
from rlhf.rollouts.store import RolloutPreferences, RolloutSegments
from rlhf.rollouts.trajectories import Trajectory, collect_trajectories

__all__ = [
    "DEFAULT_INFO_KEYS",
    "MAX_NPZ_BYTES",
    "MAX_NPZ_MEMBERS",
    "PAIRINGS",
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
