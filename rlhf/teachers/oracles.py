"""Advantage oracles: ``A*(s_t, a_t)`` of every transition of a segment batch (thesis Eq. 5).

:class:`TabularAdvantageOracle` is exact (value iteration) where the MDP is known; the DQN one is in
:mod:`rlhf.teachers.dqn`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from rlhf.arrays import Transition, readonly
from rlhf.planning import DEFAULT_GAMMA, value_iteration
from rlhf.rollouts import RolloutSegments
from rlhf.types import MDPArrays, RewardMatrix, RewardMDP, SparseTransitions, as_tabular_mdp

__all__ = ["AdvantageOracle", "TabularAdvantageOracle"]


@runtime_checkable
class AdvantageOracle(Protocol):
    """Gives ``A*(s_t, a_t)`` for every transition of a segment batch."""

    def transition_advantages(self, segments: RolloutSegments) -> NDArray[np.float64]:
        """``(N, L)``: ``A*`` of each transition (≤ 0), 0 on absorbing-state transitions."""
        ...


@dataclass(frozen=True, eq=False)
class TabularAdvantageOracle:
    """Exact ``A* = Q* − V*`` of a tabular MDP, read at the segments' tabular states (``info["state"]``).

    Args:
        advantages: ``(S, A)``, ≤ 0 (zero on terminal states), e.g. from :meth:`from_mdp`.
    """

    advantages: NDArray[np.float64] = field(repr=False)
    """``(S, A)``: A* under the true reward."""

    def __post_init__(self) -> None:
        adv = np.asarray(self.advantages, dtype=np.float64)
        if adv.ndim != 2 or adv.size == 0 or not np.all(np.isfinite(adv)):
            raise ValueError(
                f"TabularAdvantageOracle: advantages must be a finite (S, A) table, got {adv.shape}"
            )
        if adv.max() > 1e-8 * max(1.0, float(np.abs(adv).max())):
            raise ValueError(
                f"TabularAdvantageOracle: optimal advantages must be <= 0, found {adv.max():.6g}"
            )
        object.__setattr__(self, "advantages", readonly(adv, np.float64))

    @classmethod
    def from_mdp(cls, mdp: RewardMDP | MDPArrays, gamma: float = DEFAULT_GAMMA) -> TabularAdvantageOracle:
        """Value iteration on ``mdp``'s true expected reward.

        Args:
            mdp: a :class:`~rlhf.types.TabularMDP` that knows its true reward: its ``reward_matrix (S, A)``
                where it declares one (:class:`~rlhf.types.RewardMatrix`), else ``φ̄ w`` from its
                ``reward_weights``; its ``transition_sparse`` ``(S·A, S)`` where declared
                (:class:`~rlhf.types.SparseTransitions`), else ``transition_matrix (S, A, S)``
                (``DeliveryEnv``, ``DeliveryMDP``, :class:`~rlhf.types.MDPArrays`).
            gamma: discount of ``V*``/``Q*`` (the regret labels' γ).

        Raises:
            ValueError: if ``V*`` is infinite (γ = 1 and a loop that pays reward forever).
        """
        res = value_iteration(*_dynamics_and_reward(mdp), gamma)
        if res.diverged:
            raise ValueError(
                f"TabularAdvantageOracle: V* is infinite at gamma = {gamma} (a loop pays reward forever); "
                "use gamma < 1"
            )
        return cls(res.advantages)

    def transition_advantages(self, segments: RolloutSegments) -> NDArray[np.float64]:
        """``(N, L)``: ``A*(s_t, a_t)``; 0 where absorbing."""
        if segments.states is None:
            raise ValueError(
                "TabularAdvantageOracle: the segments have no tabular states (the env's info has no 'state'); "
                "use a DQNAdvantageOracle for this env"
            )
        s_count, a_count = self.advantages.shape
        if segments.n_actions != a_count or (len(segments) and segments.states.max() >= s_count):
            raise ValueError(
                f"TabularAdvantageOracle: segments (states up to {segments.states.max()}, {segments.n_actions} "
                f"actions) do not fit an MDP of {s_count} states and {a_count} actions"
            )
        adv = self.advantages[segments.states[:, :-1], segments.actions]
        return np.where(segments.absorbing, 0.0, adv)


def _dynamics_and_reward(
    mdp: RewardMDP | MDPArrays,
) -> tuple[Transition, NDArray[np.float64], NDArray[np.bool_]]:
    """``(transitions, reward (S, A), terminal_mask (S,))`` through the MDP's declared members."""
    if isinstance(mdp, MDPArrays):
        return mdp.transition, mdp.reward_matrix, mdp.terminal_mask
    p = mdp.transition_sparse if isinstance(mdp, SparseTransitions) else mdp.transition_matrix
    r = mdp.reward_matrix if isinstance(mdp, RewardMatrix) else as_tabular_mdp(mdp).reward_matrix
    return p, r, mdp.terminal_mask
