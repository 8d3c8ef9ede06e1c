"""The regret preference model's score ``g = Â_r̂`` (thesis Eq. 5–7, Algorithm 1; SPEC §2–§3).

``Â_r̂(s, a) = r̂(s, a) + γ Σ_s' P(s'|s, a) V̂(s') − V̂(s)`` (Eq. 5; on deterministic MDPs at γ = 1
its sum over a segment is Eq. 3–4's −regret). The reward ``r̂`` is a :class:`~rlhf.models.TabularScore`
or a :class:`~rlhf.models.LinearScore` (over the MDP's expected features); ``V̂`` is

* :class:`SuccessorFeatureRegret` — ``Ṽ*(s) = Σ_π softmax_π(V^π(s) / T) V^π(s)`` over a fixed policy set
  Π, with ``V^π = ψ_V^π · w`` from successor features computed once, exactly (Algorithm 1, Eq. 7);
  for a tabular r̂ the successor representation ``M_π = (I − γ P_π)^{-1}``, ``V^π = M_π R̂_π``;
* :class:`ExactRegret` — ``V*_r̂`` itself, re-planned exactly at every evaluation (policy iteration,
  warm-started from the previous one), whose gradient is that of the envelope theorem:
  ``∇_w V*_w = ψ_V^{π*_w}`` (the successor features of the current optimal policy, held constant).
"""

from __future__ import annotations

import math
from abc import abstractmethod
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.sparse as sp
import torch
from numpy.typing import NDArray

from rlhf.arrays import compact_transition
from rlhf.models.base import ScoreModel
from rlhf.models.batch import PairBatch, SegmentBatch, signed_pair_index
from rlhf.models.tabular import LinearScore, TabularScore
from rlhf.planning import DEFAULT_GAMMA, warm_policy_iteration
from rlhf.policy_solver import policy_solver
from rlhf.successor_features import PolicySet
from rlhf.types import MDPArrays

__all__ = [
    "DENSE_TORCH_LIMIT",
    "TABULAR_REGRET_LIMIT",
    "ExactRegret",
    "OptimalPolicy",
    "RegretScore",
    "SuccessorFeatureRegret",
]

TransitionFormat = Literal["auto", "dense", "sparse"]

DENSE_TORCH_LIMIT = 2000
"""``transition_format="auto"``: a dense torch ``(S·A, S)`` matrix up to this many states, sparse above."""

TABULAR_REGRET_LIMIT = 3000
"""Largest MDP for a tabular r̂ in the regret model (it keeps ``(|Π|, S, S)`` or ``(S, S)`` matrices)."""


def _torch_transition(p: NDArray[np.float64] | sp.csr_matrix, sparse: bool) -> torch.Tensor:
    s_count = p.shape[-1]
    if not sparse:
        dense = sp.csr_matrix(p).toarray() if sp.issparse(p) else np.asarray(p)
        return torch.tensor(np.array(dense).reshape(-1, s_count), dtype=torch.float64)
    coo = sp.coo_matrix(p if sp.issparse(p) else np.asarray(p).reshape(-1, s_count))
    return torch.sparse_coo_tensor(
        torch.as_tensor(np.vstack([coo.row, coo.col]), dtype=torch.long),
        torch.as_tensor(coo.data),
        (coo.shape[0], s_count),
        dtype=torch.float64,
        check_invariants=True,
    ).coalesce()


class RegretScore(ScoreModel):
    """``g = Â_r̂`` (Eq. 5) on a tabular MDP; subclasses say how ``V̂`` is computed.

    Args:
        reward: r̂, a :class:`TabularScore` or a :class:`LinearScore` built with the MDP's expected features.
        mdp: the MDP's validated arrays (:func:`rlhf.types.as_tabular_mdp`).
        gamma: discount of V̂ and Q̂.
        transition_format: torch ``P`` dense or sparse (``"auto"``: sparse above
            :data:`DENSE_TORCH_LIMIT` states or when the MDP is sparse and large).
    """

    reward: TabularScore | LinearScore
    transition: torch.Tensor
    """``(S·A, S)`` ``P`` (dense, or a coalesced sparse COO tensor if :attr:`sparse_transitions`)."""

    def __init__(
        self,
        reward: TabularScore | LinearScore,
        mdp: MDPArrays,
        gamma: float = DEFAULT_GAMMA,
        transition_format: TransitionFormat = "auto",
    ) -> None:
        super().__init__()
        if not (0.0 <= gamma <= 1.0):
            raise ValueError(f"gamma: expected a discount in [0, 1], got {gamma}")
        if transition_format not in ("auto", "dense", "sparse"):
            raise ValueError(
                f"transition_format: expected 'auto', 'dense' or 'sparse', got {transition_format!r}"
            )
        if isinstance(reward, LinearScore) and reward.expected_features is None:
            raise ValueError("reward: a LinearScore for the regret model needs the MDP's expected_features")
        s_count, a_count = mdp.n_states, mdp.n_actions
        if isinstance(reward, TabularScore) and (reward.n_states, reward.n_actions) != (s_count, a_count):
            raise ValueError(
                f"reward: table of shape {(reward.n_states, reward.n_actions)}, MDP has {(s_count, a_count)}"
            )
        self.reward = reward
        self.gamma = float(gamma)
        self.n_states = s_count
        self._n_actions = a_count
        self.planning_transition = compact_transition(mdp.transition, s_count, a_count)
        """The numpy ``P`` (dense up to 1500 states), from which the torch one is built."""
        self.terminal_mask = mdp.terminal_mask
        self.solver = policy_solver(mdp.transition, mdp.terminal_mask, self.gamma)
        """The MDP's linear solves and planning products (sparse structure built once)."""
        self.expected_features = mdp.expected_features
        sparse = transition_format == "sparse" or (
            transition_format == "auto"
            and (sp.issparse(self.planning_transition) or s_count > DENSE_TORCH_LIMIT)
        )
        self.sparse_transitions = bool(sparse)
        self.register_buffer(
            "transition", _torch_transition(self.planning_transition, sparse), persistent=False
        )
        self._transition_t: torch.Tensor | None = None

    @property
    def n_actions(self) -> int:
        return self._n_actions

    @property
    def device(self) -> torch.device:
        return self.transition.device

    # ------------------------------------------------------------------ dynamics
    def expected_next(self, v: torch.Tensor) -> torch.Tensor:
        """``(S·A,)``: ``Σ_s' P(s'|s, a) v(s')`` for ``v (S,)``."""
        if self.sparse_transitions:
            out: torch.Tensor = torch.sparse.mm(self.transition, v[:, None])[:, 0]
            return out
        return self.transition @ v

    def expected_next_transpose(self, g: torch.Tensor) -> torch.Tensor:
        """``(S,)``: ``Pᵀ g`` for ``g (S·A,)``."""
        if self.sparse_transitions:
            if self._transition_t is None or self._transition_t.device != self.transition.device:
                self._transition_t = self.transition.t().coalesce()
            back: torch.Tensor = torch.sparse.mm(self._transition_t, g[:, None])[:, 0]
            return back
        return g @ self.transition

    # ------------------------------------------------------------------ the score
    @abstractmethod
    def _values(self, r_flat: torch.Tensor) -> torch.Tensor:
        """``V̂ (S,)`` for the reward table ``r_flat (S·A,)`` (differentiable in the reward's parameters)."""

    def values(self) -> torch.Tensor:
        """``(S,)``: V̂ under the current parameters (no gradient)."""
        with torch.no_grad():
            return self._values(self.reward.flat_score_table())

    def flat_score_table(self) -> torch.Tensor:
        """``(S·A,)``: ``Â_r̂ = r̂ + γ P V̂ − V̂`` (−regret per transition)."""
        r = self.reward.flat_score_table()
        v = self._values(r)
        return r + self.gamma * self.expected_next(v) - v.repeat_interleave(self.n_actions)

    def advantage_table(self) -> torch.Tensor:
        """``(S, A)``: ``Â_r̂``."""
        return self.score_table()

    def reward_table(self) -> torch.Tensor:
        """``(S, A)``: r̂ (0 on absorbing states)."""
        return self.reward.score_table()

    def segment_scores(self, batch: SegmentBatch) -> torch.Tensor:
        adv = self.flat_score_table()
        return (adv[batch.observations * self.n_actions + batch.actions] * batch.mask).sum(dim=1)

    def score_difference(self, pairs: PairBatch) -> torch.Tensor:
        idx, sign = signed_pair_index(pairs, self.n_actions)
        return (self.flat_score_table()[idx] * sign).sum(dim=1)


class SuccessorFeatureRegret(RegretScore):
    """Regret with ``V̂ = Ṽ*``, the softmax over a policy set Π of ``V^π`` (Algorithm 1, Eq. 7).

    Args:
        reward, mdp, gamma, transition_format: see :class:`RegretScore`.
        policy_set: Π (must not contain an optimal policy for the true reward; see
            :func:`rlhf.successor_features.generate_policy_set`).
        temperature: T of the softmax (0.001 as in the reference; 0 is a hard max).
    """

    psi_v: torch.Tensor | None
    """``(|Π|, S, K)``: ψ_V^π for a linear r̂ (None for a tabular one)."""
    successor_representation: torch.Tensor | None
    """``(|Π|, S, S)``: ``M_π`` for a tabular r̂ (None for a linear one)."""
    policies: torch.Tensor | None
    """``(|Π|, S, A)``: the policies, for a tabular r̂ (None for a linear one)."""

    def __init__(
        self,
        reward: TabularScore | LinearScore,
        mdp: MDPArrays,
        policy_set: PolicySet,
        gamma: float = DEFAULT_GAMMA,
        temperature: float = 0.001,
        transition_format: TransitionFormat = "auto",
    ) -> None:
        super().__init__(reward, mdp, gamma, transition_format)
        if temperature < 0 or not math.isfinite(temperature):
            raise ValueError(f"temperature: expected >= 0, got {temperature}")
        if isinstance(reward, TabularScore) and mdp.n_states > TABULAR_REGRET_LIMIT:
            raise ValueError(
                f"a tabular r̂ in the regret model stores (|Π|, S, S) successor representations, too large for "
                f"S = {mdp.n_states} > {TABULAR_REGRET_LIMIT}; use a LinearScore"
            )
        self.temperature = float(temperature)
        self.register_buffer("psi_v", None, persistent=False)
        self.register_buffer("successor_representation", None, persistent=False)
        self.register_buffer("policies", None, persistent=False)
        self.policy_set = policy_set
        self.set_policy_set(policy_set)

    def set_policy_set(self, policy_set: PolicySet) -> None:
        """Use Π = ``policy_set``; computes its successor features (or representation) once, exactly."""
        if (policy_set.n_states, policy_set.n_actions) != (self.n_states, self.n_actions):
            raise ValueError(
                f"policy_set: policies of shape (S, A) = {(policy_set.n_states, policy_set.n_actions)}, "
                f"expected {(self.n_states, self.n_actions)}"
            )
        self.policy_set = policy_set
        pol = policy_set.policies
        term, device = self.terminal_mask, self.device
        if isinstance(self.reward, LinearScore):
            rhs = np.einsum("psa,sak->psk", pol, self.expected_features)
            psi = self.solver.solve(pol, rhs)
            self.psi_v = torch.as_tensor(psi, dtype=torch.float64, device=device)
            self.successor_representation = self.policies = None
        else:
            s_count = self.n_states
            eye = np.broadcast_to(np.eye(s_count), (len(pol), s_count, s_count)).copy()
            eye[:, term] = 0.0
            m = self.solver.solve(pol, eye)
            self.psi_v = None
            self.successor_representation = torch.as_tensor(m, dtype=torch.float64, device=device)
            self.policies = torch.tensor(np.array(pol), dtype=torch.float64, device=device)

    def policy_values(self, r_flat: torch.Tensor) -> torch.Tensor:
        """``(|Π|, S)``: ``V^π`` of every policy of Π for the reward table ``r_flat (S·A,)``."""
        if self.psi_v is not None:
            assert isinstance(self.reward, LinearScore)
            return self.psi_v @ self.reward.weights
        assert self.policies is not None and self.successor_representation is not None
        r_pi = (self.policies * r_flat.reshape(self.n_states, self.n_actions)).sum(-1)
        return torch.bmm(self.successor_representation, r_pi[:, :, None])[:, :, 0]

    def _values(self, r_flat: torch.Tensor) -> torch.Tensor:
        v_pi = self.policy_values(r_flat)
        if self.temperature == 0:
            return v_pi.max(dim=0).values
        weights = torch.softmax(v_pi / self.temperature, dim=0)
        return (weights * v_pi).sum(dim=0)


@dataclass(frozen=True, eq=False)
class OptimalPolicy:
    """One re-planning of :class:`ExactRegret`: the optimal policy and what ``V*`` is linear in under it.

    By the envelope theorem the gradient of ``V*`` is that of ``basis · θ`` with ``basis`` held constant.
    """

    actions: NDArray[np.int64]
    """``(S,)``: the optimal (deterministic) policy."""
    basis: torch.Tensor
    """Linear r̂: ψ_V^{π*} ``(S, K)``, ``V* = basis · w``; tabular r̂: ``M_{π*} (S, S)``,
    ``V* = basis · R̂_{π*}`` with ``R̂_{π*}(s) = r̂(s, π*(s))``."""


class ExactRegret(RegretScore):
    """Regret with ``V̂ = V*_r̂``, re-planned exactly whenever the score is computed (envelope theorem).

    Needs γ < 1 (policy iteration). It is exact wherever the optimal policy is unique.

    Args:
        reward, mdp, gamma, transition_format: see :class:`RegretScore`.
        max_policy_iterations: cap on the policy-iteration rounds of one re-planning.
    """

    def __init__(
        self,
        reward: TabularScore | LinearScore,
        mdp: MDPArrays,
        gamma: float = DEFAULT_GAMMA,
        transition_format: TransitionFormat = "auto",
        max_policy_iterations: int = 1000,
    ) -> None:
        if not gamma < 1.0:
            raise ValueError("gamma: the exact regret model needs gamma < 1 (policy iteration); e.g. 0.999")
        super().__init__(reward, mdp, gamma, transition_format)
        if isinstance(reward, TabularScore) and mdp.n_states > TABULAR_REGRET_LIMIT:
            raise ValueError(
                f"a tabular r̂ in the regret model stores (S, S) matrices, too large for S = {mdp.n_states} > "
                f"{TABULAR_REGRET_LIMIT}; use a LinearScore"
            )
        self.max_policy_iterations = int(max_policy_iterations)
        self._actions: NDArray[np.int64] | None = None

    @property
    def optimal_actions(self) -> NDArray[np.int64] | None:
        """``(S,)``: the optimal policy of the last re-planning (the next one's warm start)."""
        return self._actions

    def replan(self, r_flat: torch.Tensor) -> OptimalPolicy:
        """Re-plan for the reward table ``r_flat (S·A,)``: its optimal policy by policy iteration,
        warm-started from the last one, and the constant that ``V*`` is linear in under that policy."""
        s_count, a_count = self.n_states, self.n_actions
        r_np = r_flat.detach().cpu().numpy().reshape(s_count, a_count)
        init = np.argmax(r_np, axis=1) if self._actions is None else self._actions
        res = warm_policy_iteration(
            self.solver.csr,
            r_np,
            self.terminal_mask,
            self.gamma,
            init,
            self.max_policy_iterations,
            self.solver,
        )
        acts = res.actions
        self._actions = acts
        return OptimalPolicy(acts, self.policy_basis(acts))

    def policy_basis(self, actions: NDArray[np.int64]) -> torch.Tensor:
        """What ``V^π`` of the deterministic policy ``actions (S,)`` is linear in: ψ_V^π ``(S, K)`` for a
        linear r̂ (``V^π = ψ w``), ``M_π (S, S)`` for a tabular one (``V^π = M_π R̂_π``)."""
        s_count, a_count = self.n_states, self.n_actions
        pi = np.zeros((1, s_count, a_count))
        pi[0, np.arange(s_count), actions] = 1.0
        if isinstance(self.reward, LinearScore):
            rhs = np.einsum("psa,sak->psk", pi, self.expected_features)
            basis = self.solver.solve(pi, rhs)[0]
        else:
            eye = np.eye(s_count)[None].copy()
            eye[:, self.terminal_mask] = 0.0
            basis = self.solver.solve(pi, eye)[0]
        return torch.as_tensor(basis, dtype=torch.float64, device=self.device)

    def linearised_advantage(self, actions: NDArray[np.int64]) -> torch.Tensor:
        """``(S·A, K)``: the matrix ``B_π`` with ``Â = B_π w`` when ``V̂ = V^π = ψ_V^π w`` is held at the
        deterministic policy ``actions (S,)`` (linear r̂ only): ``B_π = φ̄ + γ P ψ − E ψ``. At the optimal
        policy of w this is the envelope-theorem linearisation of the exact score at w."""
        reward = self.reward
        if not isinstance(reward, LinearScore) or reward.expected_features is None:
            raise ValueError("linearised_advantage: needs a linear r̂ with the MDP's expected features")
        psi = self.policy_basis(actions)
        columns = [self.gamma * self.expected_next(psi[:, k]) for k in range(psi.shape[1])]
        return (
            reward.expected_features + torch.stack(columns, dim=1) - psi.repeat_interleave(self.n_actions, 0)
        )

    def policy_values(self, plan: OptimalPolicy, r_flat: torch.Tensor) -> torch.Tensor:
        """``V*_r̂ (S,)`` under ``plan`` (differentiable in the reward's parameters, the envelope gradient)."""
        if isinstance(self.reward, LinearScore):
            return plan.basis @ self.reward.weights
        s_count = self.n_states
        r_pi = r_flat.reshape(s_count, self.n_actions)[
            torch.arange(s_count, device=self.device), torch.as_tensor(plan.actions, device=self.device)
        ]
        return plan.basis @ r_pi

    def _values(self, r_flat: torch.Tensor) -> torch.Tensor:
        return self.policy_values(self.replan(r_flat), r_flat)
