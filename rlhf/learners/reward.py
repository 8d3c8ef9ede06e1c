"""The base of the learners of a reward r̂: its table, its weights, the policy planned on it (thesis §5)."""

from __future__ import annotations

from abc import abstractmethod
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from rlhf.arrays import compact_transition
from rlhf.learners.base import PreferenceLearner, ScoreT
from rlhf.models import LinearScore, TabularScore, TransitionScore
from rlhf.planning import DEFAULT_GAMMA, GREEDY_TIE_TOL, greedy_policy, optimal_q_values
from rlhf.policies import TabularPolicy

__all__ = ["RewardLearner"]


class RewardLearner(PreferenceLearner[ScoreT]):
    """A learner of a reward r̂; its behaviour is the maximum-entropy optimal policy of r̂ (thesis §5)."""

    @property
    def planning_gamma(self) -> float:
        """The discount :meth:`policy` plans with by default (:data:`~rlhf.planning.DEFAULT_GAMMA`)."""
        return DEFAULT_GAMMA

    @property
    @abstractmethod
    def reward_score(self) -> TransitionScore:
        """The score module holding r̂."""

    def _reward_config(self) -> dict[str, Any]:
        """``features`` (``"reward"``/``"tabular"``) for the two built-in r̂ modules, for :meth:`load`."""
        score = self.reward_score
        if isinstance(score, LinearScore):
            return {"features": "reward"}
        if isinstance(score, TabularScore):
            return {"features": "tabular"}
        return {}

    @property
    def reward_matrix(self) -> NDArray[np.float64]:
        """``(S, A)``: expected learned reward ``r̂(s, a)`` (0 on absorbing states), for planning."""
        with torch.no_grad():
            r = self.reward_score.score_table()
        return r.detach().cpu().numpy().copy()

    @property
    def weights(self) -> NDArray[np.float64]:
        """``(K,)``: learned reward weights (a linear r̂ only)."""
        score = self.reward_score
        if not isinstance(score, LinearScore):
            raise AttributeError("weights: this learner has a tabular score; use .table")
        return score.weights.detach().cpu().numpy().copy()

    @property
    def table(self) -> NDArray[np.float64]:
        """``(S, A)``: the learned free table (a tabular r̂ only; 0 on absorbing states)."""
        if not isinstance(self.reward_score, TabularScore):
            raise AttributeError(
                "table: this learner has linear reward features; use .weights or .reward_matrix"
            )
        return self.reward_matrix

    def policy(self, gamma: float | None = None, tie_tol: float = GREEDY_TIE_TOL) -> TabularPolicy:
        """The maximum-entropy optimal policy of :attr:`reward_matrix` (thesis §5), planned exactly.

        Args:
            gamma: planning discount (default: :attr:`planning_gamma`).
            tie_tol: actions within this of the best count as optimal.
        """
        g = self.planning_gamma if gamma is None else float(gamma)
        a = self.arrays
        p = compact_transition(a.transition, a.n_states, a.n_actions)
        q = optimal_q_values(p, self.reward_matrix, a.terminal_mask, g)
        return TabularPolicy(greedy_policy(q, tie_tol))
