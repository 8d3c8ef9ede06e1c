"""Hand-derived gradients of Eq. 1 for the models where they beat autograd (the learners' fast path).

With ``z = β d`` (``d`` the score differences of the pairs) and the mean cross-entropy over ``n``
pairs, ``∂L/∂z = (σ(z) − y) / n``, ``∂L/∂d = β ∂L/∂z`` and ``∂L/∂log β = Σ z ∂L/∂z``; each model's
vector–Jacobian product maps ``∂L/∂d`` to its parameters without building an autograd graph:

* :class:`~rlhf.models.LinearScore`: ``d = ΔΦ w``, so ``∂L/∂w = ΔΦᵀ ∂L/∂d``;
* :class:`~rlhf.models.TabularScore`: ``d = X g`` with ``X (N, S·A)`` the sparse signed visit counts of the
  pairs, so ``∂L/∂g = Xᵀ ∂L/∂d`` (masked on absorbing rows);
* :class:`~rlhf.models.SuccessorFeatureRegret` (Eq. 5, 7): ``Â = r + γ P Ṽ − Ṽ``,
  ``Ṽ = Σ_π softmax(V^π / T) V^π``, so for an upstream ``g_Â``: ``g_Ṽ = γ Pᵀ g_Â − Σ_a g_Â(·, a)``,
  ``g_{V^π} = g_Ṽ · W_π (1 + (V^π − Ṽ) / T)`` (the arg-max policy for ``T = 0``), then
  ``V^π = ψ^π w`` (linear r̂) or ``M_π R̂_π`` (tabular r̂). On small MDPs the maps ``γ P − E`` and
  ``[M_π diag(π)]_π`` are precomputed once, replacing several small products per step by one.
* :class:`~rlhf.models.ExactRegret` (Eq. 5 with ``V̂ = V*_r̂``): the same ``g_V̂``, and by the envelope
  theorem ``V*_w = ψ_V^{π*_w} w`` with ψ held constant (``M_{π*} R̂_{π*}`` for a tabular r̂), so
  ``∂L/∂w = Φ̄ᵀ g_Â + ψᵀ g_V`` — what autograd through one re-planning returns, without its graph.

Each runs on a :class:`~rlhf.models.PairBatch` or, full batch, on the dataset's sufficient statistics
(:mod:`rlhf.learners._pair_statistics`: distinct segments and pairs, or distinct ``ΔΦ`` rows), where
``d`` has one entry per distinct row and the loss weights each by its number of pairs.

:func:`analytic_gradient` is the one entry point: it returns ``None`` for any other model (the
learner then uses autograd). The tests check every formula against autograd.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Protocol

import torch

from rlhf.learners._pair_statistics import FeaturePairs, TablePairs, Targets
from rlhf.models import (
    ExactRegret,
    LinearScore,
    PairBatch,
    PreferenceModel,
    RegretScore,
    ScoreModel,
    SuccessorFeatureRegret,
    TabularScore,
    feature_difference,
    signed_pair_index,
)

__all__ = [
    "ANALYTIC_MAP_LIMIT",
    "AnalyticGradient",
    "ScoreVJP",
    "TrainingData",
    "analytic_gradient",
    "loss_and_gradients",
]

#: Largest precomputed linear map (entries) of the regret gradient.
ANALYTIC_MAP_LIMIT = 1 << 20

VJP = Callable[[torch.Tensor], torch.Tensor]

TrainingData = PairBatch | TablePairs | FeaturePairs
"""What a hand-derived gradient runs on: the pairs as tensors, or their sufficient statistics."""


class ScoreVJP(Protocol):
    """Score differences ``d (n,)`` of the pairs ``rows`` (all for ``None``) and ``g_d ↦ ∂(g_d·d)/∂θ``."""

    def __call__(self, rows: torch.Tensor | None) -> tuple[torch.Tensor, VJP]: ...


class _Gather:
    """``d = (t[idx] · sign).sum(1)`` for a flat table ``t`` and its transpose, over all or some pairs."""

    def __init__(self, pairs: PairBatch, n_rows: int, n_actions: int) -> None:
        self.idx, self.sign = signed_pair_index(pairs, n_actions)
        self.n_rows = n_rows
        self._x: tuple[torch.Tensor, torch.Tensor] | None = None

    def signed_counts(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``X (N, S·A)`` of signed visit counts (``d = X t``) and ``Xᵀ``, sparse CSR (built once)."""
        if self._x is None:
            n, width = self.idx.shape
            rows = torch.arange(n, device=self.idx.device).repeat_interleave(width)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # "sparse CSR support is in beta"
                coo = torch.sparse_coo_tensor(
                    torch.stack([rows, self.idx.reshape(-1)]),
                    self.sign.repeat(n),
                    (n, self.n_rows),
                    dtype=torch.float64,
                )
                self._x = coo.coalesce().to_sparse_csr(), coo.t().coalesce().to_sparse_csr()
        return self._x

    def __call__(self, table: torch.Tensor, rows: torch.Tensor | None) -> tuple[torch.Tensor, VJP]:
        if rows is None:
            x, xt = self.signed_counts()
            return torch.mv(x, table), lambda g_d: torch.mv(xt, g_d)
        idx = self.idx[rows]
        sign = self.sign
        d = (table[idx] * sign).sum(dim=1)

        def vjp(g_d: torch.Tensor) -> torch.Tensor:
            out = torch.zeros(table.shape[0], dtype=table.dtype, device=table.device)
            return out.index_add_(0, idx.reshape(-1), (g_d[:, None] * sign).reshape(-1))

        return d, vjp


class TableGather(Protocol):
    """``d = X t`` for a flat table ``t`` over all pairs (``rows=None``) or some, and ``g_d ↦ Xᵀ g_d``."""

    def __call__(self, table: torch.Tensor, rows: torch.Tensor | None) -> tuple[torch.Tensor, VJP]: ...


class _StatisticsGather:
    """:class:`TableGather` over the distinct pairs of :class:`TablePairs` (full batch only)."""

    def __init__(self, stats: TablePairs) -> None:
        self.stats = stats

    def __call__(self, table: torch.Tensor, rows: torch.Tensor | None) -> tuple[torch.Tensor, VJP]:
        if rows is not None:
            raise ValueError("pair statistics: full batch only (rows must be None)")
        return self.stats.differences(table), self.stats.differences_transpose


def _table_gather(data: TrainingData, n_rows: int, n_actions: int) -> TableGather:
    if isinstance(data, TablePairs):
        if data.n_table != n_rows:
            raise ValueError(
                f"pair statistics: built for a table of {data.n_table} entries, the model has {n_rows}"
            )
        return _StatisticsGather(data)
    if isinstance(data, FeaturePairs):
        raise ValueError("pair statistics: feature differences do not determine a table model's scores")
    return _Gather(data, n_rows, n_actions)


class _LinearVJP:
    def __init__(self, model: LinearScore, data: TrainingData) -> None:
        self.model = model
        if isinstance(data, TablePairs):
            raise ValueError("pair statistics: a linear score reads feature differences, not table indices")
        self.dphi = data.rows if isinstance(data, FeaturePairs) else feature_difference(data)

    def __call__(self, rows: torch.Tensor | None) -> tuple[torch.Tensor, VJP]:
        dphi = self.dphi if rows is None else self.dphi[rows]
        return dphi @ self.model.weights, lambda g: g @ dphi


class _TabularVJP:
    def __init__(self, model: TabularScore, data: TrainingData) -> None:
        self.model = model
        self.gather = _table_gather(data, model.n_states * model.n_actions, model.n_actions)

    def __call__(self, rows: torch.Tensor | None) -> tuple[torch.Tensor, VJP]:
        mask = self.model.mask
        d, vjp_flat = self.gather(self.model.flat_score_table(), rows)
        return d, lambda g: vjp_flat(g).reshape(mask.shape) * mask


class _RegretVJP:
    """What both regret models share: ``Â = r + (γ P − E) V̂`` and ``g_V̂ = (γ P − E)ᵀ g_Â``."""

    def __init__(self, model: RegretScore, data: TrainingData) -> None:
        s_count, a_count = model.n_states, model.n_actions
        self.gather = _table_gather(data, s_count * a_count, a_count)
        self.q: torch.Tensor | None = None
        self.qt: torch.Tensor | None = None
        if not model.sparse_transitions and s_count * a_count * s_count <= ANALYTIC_MAP_LIMIT:
            e = torch.eye(s_count, dtype=torch.float64, device=model.device).repeat_interleave(a_count, 0)
            self.q = model.gamma * model.transition - e
            self.qt = self.q.T.contiguous()
        self.regret = model

    def _advantage(self, r: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """``Â = r + γ P v − v`` (flat ``(S·A,)``)."""
        if self.q is not None:
            return torch.addmv(r, self.q, v)
        model = self.regret
        return r + model.gamma * model.expected_next(v) - v.repeat_interleave(model.n_actions)

    def _value_gradient(self, g_adv: torch.Tensor) -> torch.Tensor:
        """``g_Ṽ = γ Pᵀ g_Â − Σ_a g_Â(·, a)``."""
        model = self.regret
        if self.qt is not None:
            return torch.mv(self.qt, g_adv)
        s_count, a_count = model.n_states, model.n_actions
        return model.gamma * model.expected_next_transpose(g_adv) - g_adv.reshape(s_count, a_count).sum(1)


class _SuccessorFeatureVJP(_RegretVJP):
    """The forward of :meth:`SuccessorFeatureRegret.flat_score_table` and its hand-written backward."""

    def __init__(self, model: SuccessorFeatureRegret, data: TrainingData) -> None:
        super().__init__(model, data)
        self.model = model
        s_count, a_count = model.n_states, model.n_actions
        self.b: torch.Tensor | None = None
        m, pol = model.successor_representation, model.policies
        if (
            m is not None
            and pol is not None
            and m.shape[0] * s_count * s_count * a_count <= ANALYTIC_MAP_LIMIT
        ):
            self.b = (m[:, :, :, None] * pol[:, None, :, :]).reshape(m.shape[0] * s_count, -1)

    def _policy_values(self, r: torch.Tensor) -> torch.Tensor:
        if self.b is not None:
            return torch.mv(self.b, r).reshape(-1, self.model.n_states)
        return self.model.policy_values(r)

    def __call__(self, rows: torch.Tensor | None) -> tuple[torch.Tensor, VJP]:
        model = self.model
        r = model.reward.flat_score_table()
        v_pi = self._policy_values(r)
        temp = model.temperature
        if temp == 0:
            v, arg = v_pi.max(dim=0)
            dv_dvpi = None
        else:
            w_pi = torch.softmax(v_pi / temp, dim=0)
            v = (w_pi * v_pi).sum(dim=0)
            dv_dvpi = torch.addcmul(w_pi, w_pi, v_pi - v, value=1.0 / temp)  # ∂Ṽ(s)/∂V^π(s)
        d, vjp_adv = self.gather(self._advantage(r, v), rows)

        def vjp(g_d: torch.Tensor) -> torch.Tensor:
            g_adv = vjp_adv(g_d)  # (S·A,)
            g_v = self._value_gradient(g_adv)
            if dv_dvpi is None:
                g_vpi = torch.zeros_like(v_pi).scatter_(0, arg[None], g_v[None])
            else:
                g_vpi = dv_dvpi * g_v
            return self._reward_gradient(g_adv, g_vpi)

        return d, vjp

    def _reward_gradient(self, g_adv: torch.Tensor, g_vpi: torch.Tensor) -> torch.Tensor:
        """The gradient of the reward parameters from ``g_Â (S·A,)`` and ``g_{V^π} (|Π|, S)``."""
        model = self.model
        reward = model.reward
        if isinstance(reward, LinearScore):
            psi = model.psi_v
            assert psi is not None and reward.expected_features is not None
            return torch.addmv(
                reward.expected_features.T @ g_adv, psi.reshape(-1, psi.shape[-1]).T, g_vpi.reshape(-1)
            )
        s_count, a_count = model.n_states, model.n_actions
        if self.b is not None:
            g_r = torch.addmv(g_adv, self.b.T, g_vpi.reshape(-1)).reshape(s_count, a_count)
        else:
            m, pol = model.successor_representation, model.policies
            assert m is not None and pol is not None
            g_rpi = torch.bmm(m.transpose(1, 2), g_vpi[:, :, None])  # (P, S, 1)
            g_r = g_adv.reshape(s_count, a_count) + (pol * g_rpi).sum(0)
        return g_r * reward.mask


class _ExactRegretVJP(_RegretVJP):
    """The forward of :meth:`ExactRegret.flat_score_table` (one re-planning) and its envelope backward."""

    def __init__(self, model: ExactRegret, data: TrainingData) -> None:
        super().__init__(model, data)
        self.model = model

    def __call__(self, rows: torch.Tensor | None) -> tuple[torch.Tensor, VJP]:
        model = self.model
        reward = model.reward
        r = reward.flat_score_table()
        plan = model.replan(r)
        d, vjp_adv = self.gather(self._advantage(r, model.policy_values(plan, r)), rows)

        def vjp(g_d: torch.Tensor) -> torch.Tensor:
            g_adv = vjp_adv(g_d)
            g_v = self._value_gradient(g_adv)
            if isinstance(reward, LinearScore):
                assert reward.expected_features is not None
                return torch.addmv(reward.expected_features.T @ g_adv, plan.basis.T, g_v)
            s_count, a_count = model.n_states, model.n_actions
            g_r = g_adv.reshape(s_count, a_count).clone()
            states = torch.arange(s_count, device=g_r.device)
            acts = torch.as_tensor(plan.actions, device=g_r.device)
            g_r[states, acts] += plan.basis.T @ g_v  # V* = M R̂_{π*}: one action per state
            return g_r * reward.mask

        return d, vjp


AnalyticGradient = ScoreVJP


def analytic_gradient(score: ScoreModel, data: TrainingData) -> ScoreVJP | None:
    """The hand-derived score VJP of ``score`` on ``data`` (pairs or their statistics), or ``None`` where
    autograd must be used.

    Exact types only: a subclass may change the forward, so it gets autograd.

    Raises:
        ValueError: statistics of the wrong kind for the score.
    """
    if type(score) is LinearScore:
        return _LinearVJP(score, data)
    if type(score) is TabularScore:
        return _TabularVJP(score, data)
    rewards = (LinearScore, TabularScore)
    if type(score) is SuccessorFeatureRegret and type(score.reward) in rewards:
        return _SuccessorFeatureVJP(score, data)
    if type(score) is ExactRegret and type(score.reward) in rewards:
        return _ExactRegretVJP(score, data)
    return None


def loss_and_gradients(
    model: PreferenceModel[ScoreModel],
    score_vjp: ScoreVJP,
    targets: Targets,
    rows: torch.Tensor | None,
    *,
    beta: torch.Tensor | float | None,
    weight_decay: float,
    fit_score: bool,
    fit_beta: bool,
) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
    """The loss of Eq. 1 (plus ``weight_decay · ‖θ‖² / 2``), the logits and the gradients, by hand.

    ``targets``: the labels of the pairs (or rows) that ``score_vjp(rows)`` scores — for a minibatch
    ``rows``, those pairs' labels. ``beta``: β when it is fixed (saves recomputing it; the float ``1.0``
    makes the logits ``z`` the score differences themselves, which may be a buffer the VJP reuses). Gradients come in
    the order of the trainable parameters: the score's (one tensor) if ``fit_score``, then ``log β`` if
    ``fit_beta``. Must be called under ``torch.no_grad()``.
    """
    d, vjp = score_vjp(rows)
    if beta is None:
        beta = model.scale()
    z = d if isinstance(beta, float) and beta == 1.0 else beta * d  # β = 1: no (R,) product a step
    n = targets.n_pairs
    loss = targets.loss(z)
    residual = targets.residual(z)  # n ∂L/∂z
    grads: list[torch.Tensor] = []
    score_params = list(model.score.parameters()) if weight_decay else []
    if weight_decay:
        loss = loss + 0.5 * weight_decay * sum((q**2).sum() for q in score_params)
    if fit_score:
        g = vjp(residual) * (beta / n)  # the VJP is linear: scale the (small) result, not the residual
        if weight_decay:
            g = g + weight_decay * score_params[0]
        grads.append(g)
    if fit_beta:
        grads.append(torch.dot(residual, z) / n)
    return loss, z, grads
