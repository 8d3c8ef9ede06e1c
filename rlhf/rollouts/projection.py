"""Exact evaluation of a neural policy: its projection onto the tabular states of an env."""

from __future__ import annotations

from typing import Any, cast

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from rlhf.evaluation import PolicyEvaluator
from rlhf.planning import DEFAULT_GAMMA
from rlhf.rollouts.base import PolicyPredictor, TabularObservations, check_count, check_policy
from rlhf.types import RewardMDP

__all__ = ["project_policy", "projected_scaled_return"]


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
    check_policy(policy)
    n_actions = check_count("n_actions", n_actions)
    batch_size = check_count("batch_size", batch_size)
    if isinstance(observations, TabularObservations):
        if n_states is None:
            raise ValueError("project_policy: pass n_states with an env (its number of tabular states)")

        def read(idx: NDArray[np.int64]) -> NDArray[Any]:
            return observations.state_observations(idx)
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
