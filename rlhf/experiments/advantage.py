"""Pure helpers for the Â* experiments (thesis §7: Figs. 8–10 and §7.3).

A learned optimal-advantage table ``Â* (S, A)`` can be used in three ways (SPEC §4):

* **greedy Â***: the maximum-entropy greedy policy over ``Â*(s, ·)`` (uniform over near-ties);
* **Â* mistaken for reward**: value iteration with ``Â*`` as the reward, then the maximum-entropy
  optimal policy of ``Q*_{r=Â*}``;
* **shifted Â* as reward**: the same with ``Â*(s, a) − max_a' Â*(s, a')``. Its maximum is 0 in every
  state, so (Theorem 7.1, Corollary 7.1) ``V*_{r=shifted} = 0``, ``Q*_{r=shifted} = shifted`` and its
  optimal policy is exactly greedy Â*.

Everything here works on arrays and a :class:`~rlhf.evaluation.PolicyEvaluator`; nothing imports the
delivery domain. The shift itself is :func:`rlhf.wrappers.shift_advantage`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rlhf.evaluation import PolicyEvaluator
from rlhf.planning import max_entropy_optimal_policy
from rlhf.wrappers import shift_advantage

#: The three uses of a learned Â* compared in §7.3, as result keys.
__all__ = [
    "ADVANTAGE_USES",
    "AdvantagePolicies",
    "advantage_policies",
    "max_advantage",
    "same_greedy_actions",
    "score_advantage",
    "shift_advantage",
]

ADVANTAGE_USES: tuple[str, ...] = ("greedy_advantage", "advantage_as_reward", "shifted_advantage_as_reward")


def _check_table(table: NDArray[Any], where: str = "advantage table") -> NDArray[np.float64]:
    a = np.asarray(table, dtype=np.float64)
    if a.ndim != 2:
        raise ValueError(f"{where}: expected shape (S, A), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{where}: contains NaN or infinite values")
    return a


def max_advantage(table: NDArray[np.float64], states: NDArray[np.bool_] | None = None) -> NDArray[np.float64]:
    """``max_a Â*(s, a)`` for every state, or only for the states where ``states`` is True.

    For the true A* this is 0 everywhere (A* = Q* − V*); how far a learned Â* is from 0 is what
    Figs. 8–9 measure.

    Args:
        table: ``(S, A)``.
        states: ``(S,)`` boolean mask (e.g. ``initial_state_dist > 0``: the non-terminal, non-house cells).

    Returns:
        ``(S,)``, or ``(n,)`` for the ``n`` selected states.
    """
    a = _check_table(table)
    m: NDArray[np.float64] = a.max(axis=1)
    if states is None:
        return m
    mask = np.asarray(states, dtype=bool)
    if mask.shape != (a.shape[0],):
        raise ValueError(f"states: expected a boolean mask of shape ({a.shape[0]},), got {mask.shape}")
    picked: NDArray[np.float64] = m[mask]
    return picked


@dataclass(frozen=True)
class AdvantagePolicies:
    """The three ``(S, A)`` policies induced by one Â* table (see the module docstring)."""

    greedy_advantage: NDArray[np.float64]
    advantage_as_reward: NDArray[np.float64]
    shifted_advantage_as_reward: NDArray[np.float64]

    def as_dict(self) -> dict[str, NDArray[np.float64]]:
        return {k: getattr(self, k) for k in ADVANTAGE_USES}


def advantage_policies(evaluator: PolicyEvaluator, table: NDArray[np.float64]) -> AdvantagePolicies:
    """Greedy Â*, the optimal policy of Q*_{r=Â*} and that of Q*_{r=shifted Â*} on ``evaluator``'s MDP.

    Args:
        evaluator: dynamics, discount and tie tolerance (``evaluator.tie_tol``) of the MDP.
        table: ``(S, A)`` learned Â*.
    """
    a = _check_table(table)
    if a.shape != (evaluator.n_states, evaluator.n_actions):
        raise ValueError(
            f"advantage table: expected shape ({evaluator.n_states}, {evaluator.n_actions}), got {a.shape}"
        )
    return AdvantagePolicies(
        greedy_advantage=max_entropy_optimal_policy(a, evaluator.tie_tol),
        advantage_as_reward=evaluator.policy_for_reward(a),
        shifted_advantage_as_reward=evaluator.policy_for_reward(shift_advantage(a)),
    )


def score_advantage(evaluator: PolicyEvaluator, table: NDArray[np.float64]) -> dict[str, float]:
    """Scaled returns (under the true reward) of the three uses of ``table`` (keys :data:`ADVANTAGE_USES`)."""
    policies = advantage_policies(evaluator, table).as_dict()
    return {k: float(evaluator.scaled_return(pi)) for k, pi in policies.items()}


def same_greedy_actions(first: NDArray[np.float64], second: NDArray[np.float64], tol: float = 1e-6) -> bool:
    """Whether two ``(S, A)`` tables have the same near-optimal action sets in every state."""
    a, b = _check_table(first, "first"), _check_table(second, "second")
    if a.shape != b.shape:
        raise ValueError(f"tables: shapes differ, {a.shape} vs {b.shape}")
    return bool(
        np.array_equal(a >= a.max(axis=1, keepdims=True) - tol, b >= b.max(axis=1, keepdims=True) - tol)
    )
