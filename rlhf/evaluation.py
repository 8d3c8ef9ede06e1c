"""Scoring policies on one MDP under its **true** reward (thesis §5, SPEC §5).

:class:`PolicyEvaluator` caches J(π*) and J(uniform random) for repeated scoring by scaled return
``(J(π) − J(uniform)) / (J(π*) − J(uniform))``: 1 = optimal, 0 = uniform random, < 0 worse than random.
Evaluation is exact (a linear solve, :func:`rlhf.planning.policy_evaluation`), never by rollouts.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from rlhf.arrays import (
    Transition,
    as_transition,
    check_gamma,
    check_reward,
    check_terminal_mask,
    check_vector,
)
from rlhf.planning import (
    DEFAULT_GAMMA,
    GREEDY_TIE_TOL,
    expected_return,
    max_entropy_optimal_policy,
    policy_evaluation,
    scaled_return,
    uniform_random_policy,
    value_iteration,
)
from rlhf.types import MDPArrays, PolicyTable, RewardMatrix, RewardMDP, SparseTransitions, as_tabular_mdp

__all__ = ["PolicyEvaluator"]


class PolicyEvaluator:
    """Scores policies on one MDP under its **true** reward; caches J(π*) and J(uniform).

    Args:
        transition_matrix: ``(S, A, S)`` dense or ``(S·A, S)`` sparse.
        reward_matrix: ``(S, A)`` true expected reward.
        terminal_mask: ``(S,)``.
        initial_state_dist: ``(S,)`` D0.
        gamma: evaluation discount (default 0.999 as in the reference).
        tie_tol: tolerance of the max-entropy optimal policy.

    Raises:
        ValueError: if V* under the true reward is infinite (γ = 1 and a loop that pays reward).
        NonTerminatingPolicyError: at γ = 1, if π* or the uniform random policy never terminates from
            a start state.
    """

    def __init__(
        self,
        transition_matrix: Transition,
        reward_matrix: NDArray[np.float64],
        terminal_mask: NDArray[np.bool_],
        initial_state_dist: NDArray[np.float64],
        gamma: float = DEFAULT_GAMMA,
        tie_tol: float = GREEDY_TIE_TOL,
    ) -> None:
        self.transition, self.n_states, self.n_actions = as_transition(transition_matrix)
        self.reward_matrix = check_reward(reward_matrix, self.n_states, self.n_actions)
        self.terminal_mask = check_terminal_mask(terminal_mask, self.n_states)
        self.initial_state_dist = check_vector("initial_state_dist", initial_state_dist, self.n_states)
        self.gamma = check_gamma(gamma)
        self.tie_tol = tie_tol
        self.optimal = value_iteration(self.transition, self.reward_matrix, self.terminal_mask, gamma)
        if self.optimal.diverged:
            raise ValueError(
                f"PolicyEvaluator: no optimal return under the true reward at gamma = {gamma} (V* is "
                "infinite: a loop pays reward forever), so scaled returns are undefined; evaluate with "
                "gamma < 1"
            )
        self.optimal_policy = max_entropy_optimal_policy(self.optimal.q_values, tie_tol)
        self.optimal_return = self.average_return(self.optimal_policy)
        self.random_return = self.average_return(uniform_random_policy(self.n_states, self.n_actions))

    @classmethod
    def from_mdp(
        cls, mdp: RewardMDP | MDPArrays, gamma: float = DEFAULT_GAMMA, tie_tol: float = GREEDY_TIE_TOL
    ) -> PolicyEvaluator:
        """From any :class:`~rlhf.types.TabularMDP` that knows its true reward.

        The reward is the MDP's ``reward_matrix`` where it declares one (:class:`~rlhf.types.RewardMatrix`),
        else ``φ̄ w`` from its ``reward_weights``; the dynamics its ``transition_sparse`` where declared.
        """
        if isinstance(mdp, MDPArrays):
            return cls(
                mdp.transition, mdp.reward_matrix, mdp.terminal_mask, mdp.initial_state_dist, gamma, tie_tol
            )
        p = mdp.transition_sparse if isinstance(mdp, SparseTransitions) else mdp.transition_matrix
        r = mdp.reward_matrix if isinstance(mdp, RewardMatrix) else as_tabular_mdp(mdp).reward_matrix
        return cls(p, r, mdp.terminal_mask, mdp.initial_state_dist, gamma, tie_tol)

    def values(self, policy: NDArray[np.float64] | PolicyTable) -> NDArray[np.float64]:
        """``V^π (S,)`` under the true reward (exact)."""
        return policy_evaluation(
            self.transition,
            self.reward_matrix,
            policy,
            self.terminal_mask,
            self.gamma,
            states=self.initial_state_dist > 0,
        )

    def average_return(self, policy: NDArray[np.float64] | PolicyTable) -> float:
        """``J(π) = Σ_s D0(s) V^π(s)``."""
        return expected_return(self.values(policy), self.initial_state_dist)

    def scaled_return(self, policy: NDArray[np.float64] | PolicyTable) -> float:
        """Scaled return of ``policy`` (an ``(S, A)`` table or a policy object; 1 optimal, 0 uniform random)."""
        return scaled_return(self.average_return(policy), self.optimal_return, self.random_return)

    def policy_for_reward(self, reward_matrix: NDArray[np.float64]) -> NDArray[np.float64]:
        """Max-entropy optimal policy of a (learned) reward ``(S, A)`` on these dynamics (thesis §5).

        At γ = 1 a learned reward with a paying loop has no finite optimum; the policy is then the
        greedy one of value iteration's last sweep (usually the loop, whose evaluation under the true
        reward raises :class:`NonTerminatingPolicyError`).
        """
        res = value_iteration(self.transition, reward_matrix, self.terminal_mask, self.gamma)
        return max_entropy_optimal_policy(res.q_values, self.tie_tol)
