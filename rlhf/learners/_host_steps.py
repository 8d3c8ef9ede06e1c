"""Full-batch Adam on the host for the low-dimensional learners: the hand-derived step in NumPy float64.

A step of the partial-return learner with a linear r̂ (6 parameters, a few hundred distinct ``ΔΦ`` rows)
costs ≈ 0.16 ms through torch, nearly all of it per-operation dispatch (≈ 3–8 µs a call against
≈ 1 µs for NumPy); the successor-feature regret step is ≈ 20 such calls. On the CPU, for the scores
whose statistics are small vectors and matrices (:class:`~rlhf.models.LinearScore` on
:class:`~rlhf.learners._pair_statistics.FeaturePairs`; :class:`~rlhf.models.TabularScore` and
:class:`~rlhf.models.SuccessorFeatureRegret` on :class:`~rlhf.learners._pair_statistics.TablePairs`),
:class:`HostStep` runs the same formulas as :mod:`rlhf.learners._gradients` on NumPy views of the
parameters' memory (so the torch parameters are always current), with Adam's update written out as
``torch.optim.adam.adam`` computes it. Where a step is dominated by per-row work (≥ :data:`TORCH_ROWS`
distinct rows) the loss's elementwise part runs as torch ops on the same memory: torch's vectorised
``exp`` and ``log`` are ≈ 3× NumPy's at 100k rows (``benchmarks/learning.py steps``).

Eq. 1 per row, with ``t = 1 + e^{−z}``: ``BCE(z, y) = (1 − y) z + log t`` and ``σ(z) = 1 / t``; one
``exp`` and one ``log`` give loss and residual. Where some ``z < −700`` (``e^{−z}`` would overflow)
the stable form ``max(−z, 0) + log1p(e^{−|z|})`` is used.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence

import numpy as np
import scipy.sparse as sp
import torch
from numpy.typing import NDArray

from rlhf.learners._pair_statistics import FeaturePairs, GroupedLabels, TablePairs
from rlhf.models import LinearScore, ScoreModel, SuccessorFeatureRegret, TabularScore

__all__ = ["HOST_MAP_LIMIT", "TORCH_ROWS", "HostAdam", "HostLabels", "Kernel", "host_kernel"]

Array = NDArray[np.float64]
VJP = Callable[[Array], Array]

TORCH_ROWS = 4096
"""From this many distinct rows the loss's elementwise part runs as torch ops (vectorised exp / log)."""

HOST_MAP_LIMIT = 1 << 21
"""Largest dense ``(S·A, S)`` map ``γ P − E`` (entries) kept for the regret step; a sparse one above."""

_OVERFLOW = 700.0
_UNDERFLOW = -746.0
"""``exp(x) = 0`` in float64 below this (−745.13…)."""


class HostLabels:
    """Eq. 1 over the distinct rows of :class:`GroupedLabels`: the mean loss and ``Σ_pairs σ(z) − y``."""

    def __init__(self, labels: GroupedLabels) -> None:
        y = labels.label_means.detach().cpu().numpy()
        c = None if labels.counts is None else labels.counts.detach().cpu().numpy()
        self.n_pairs = labels.n_pairs
        self.counts = c
        self.cy: Array = y.copy() if c is None else c * y
        self.c1y: Array = 1.0 - y if c is None else c * (1.0 - y)
        self.use_torch = y.shape[0] >= TORCH_ROWS
        self._c1y, self._cy = torch.from_numpy(self.c1y), torch.from_numpy(self.cy)
        self._counts = None if c is None else torch.from_numpy(c)
        self._buffers: tuple[torch.Tensor, torch.Tensor] | None = None

    def evaluate(self, z: Array) -> tuple[float, Array]:
        """``(mean cross-entropy over the pairs, residual (rows,))`` for logits ``z`` (one per row)."""
        if self.use_torch:
            loss, residual = self._torch(z)
            if math.isfinite(loss):
                return loss, residual
        elif z.size == 0 or z.min() >= -_OVERFLOW:
            t = np.negative(z)
            np.exp(t, out=t)
            t += 1.0
            logs = np.log(t)
            total = float(np.dot(self.c1y, z)) + float(
                logs.sum() if self.counts is None else np.dot(self.counts, logs)
            )
            np.reciprocal(t, out=t)
            if self.counts is not None:
                t *= self.counts
            t -= self.cy
            return total / self.n_pairs, t
        return self._stable(z)

    def _torch(self, z: Array) -> tuple[float, Array]:
        if self._buffers is None:
            self._buffers = (
                torch.empty(z.shape, dtype=torch.float64),
                torch.empty(z.shape, dtype=torch.float64),
            )
        t, logs = self._buffers
        zt = torch.from_numpy(z)
        torch.neg(zt, out=t).exp_().add_(1.0)
        torch.log(t, out=logs)
        total = float(torch.dot(self._c1y, zt))
        if self._counts is None:
            total += float(logs.sum())
            t.reciprocal_().sub_(self._cy)
        else:
            total += float(torch.dot(self._counts, logs))
            t.reciprocal_().mul_(self._counts).sub_(self._cy)
        return total / self.n_pairs, t.numpy()

    def _stable(self, z: Array) -> tuple[float, Array]:
        e = np.exp(-np.abs(z))
        per_row = self.c1y * z + (np.maximum(-z, 0.0) + np.log1p(e)) * (
            1.0 if self.counts is None else self.counts
        )
        sig = np.where(z >= 0, 1.0, e) / (1.0 + e)
        residual = sig - self.cy if self.counts is None else sig * self.counts - self.cy
        return float(per_row.sum()) / self.n_pairs, residual


class HostAdam:
    """``torch.optim.adam.adam`` (betas 0.9, 0.999, eps 1e-8; no weight decay, amsgrad or maximize) on
    NumPy arrays, updated in place; the same arithmetic as its fused CPU kernel."""

    def __init__(self, params: Sequence[Array], beta1: float = 0.9, beta2: float = 0.999, eps: float = 1e-8):
        self.params = list(params)
        self.exp_avgs = [np.zeros_like(p) for p in self.params]
        self.exp_avg_sqs = [np.zeros_like(p) for p in self.params]
        self.beta1, self.beta2, self.eps = beta1, beta2, eps
        self.step_count = 0

    def step(self, grads: Sequence[Array], lr: float) -> None:
        self.step_count += 1
        b1, b2 = self.beta1, self.beta2
        step_size = lr / (1.0 - b1**self.step_count)
        bc2_sqrt = math.sqrt(1.0 - b2**self.step_count)
        for p, g, m, v in zip(self.params, grads, self.exp_avgs, self.exp_avg_sqs):
            m *= b1
            m += g * (1.0 - b1)
            v *= b2
            v += g * g * (1.0 - b2)
            denom = np.sqrt(v)
            denom /= bc2_sqrt
            denom += self.eps
            p -= step_size * m / denom


# ---------------------------------------------------------------------------------------------- kernels
def _bincount(index: NDArray[np.intp], weights: Array, n: int) -> Array:
    """``out[i] = Σ_{k: index[k] = i} weights[k]`` (``(n,)`` float64)."""
    return np.asarray(np.bincount(index, weights, n), dtype=np.float64)


class _LinearRows:
    """``d = ΔΦ w`` over the distinct rows; ``∂(g·d)/∂w = ΔΦᵀ g``."""

    def __init__(self, score: LinearScore, data: FeaturePairs) -> None:
        self.rows = np.ascontiguousarray(data.rows.detach().cpu().numpy())
        self.w = score.weights.detach().numpy()

    def __call__(self) -> tuple[Array, VJP]:
        rows = self.rows
        return rows @ self.w, lambda g: g @ rows


class _PairDifferences:
    """``z = s[first] − s[second]`` over the distinct pairs and its transpose ``g ↦ Σ_first g − Σ_second g``.

    The pairs come sorted by their first segment (:func:`~rlhf.learners._pair_statistics.table_pairs`
    numbers them in key order), so ``s[first]`` is a repeat and its transpose a run of segment sums.
    """

    def __init__(self, first: NDArray[np.intp], second: NDArray[np.intp], n_segments: int) -> None:
        self.first, self.second, self.n_segments = first, second, n_segments
        self.sorted = bool(np.all(first[1:] >= first[:-1]))
        counts = np.bincount(first, minlength=n_segments)
        self.repeats = counts
        self.present = np.flatnonzero(counts)
        self.starts = np.concatenate([[0], np.cumsum(counts[self.present])[:-1]]).astype(np.intp)
        self.use_torch = first.size >= TORCH_ROWS
        self.second_t = torch.from_numpy(second.astype(np.int64))
        self.buffer = np.empty(first.size)

    def __call__(self, s: Array) -> Array:
        z: Array = np.repeat(s, self.repeats) if self.sorted else s[self.first]
        if self.use_torch:
            torch.index_select(torch.from_numpy(s), 0, self.second_t, out=torch.from_numpy(self.buffer))
            z -= self.buffer
        else:
            z -= s[self.second]
        return z

    def transpose(self, g: Array) -> Array:
        u = self.n_segments
        if self.sorted and self.present.size:
            out = np.zeros(u)
            out[self.present] = np.add.reduceat(g, self.starts)
        else:
            out = _bincount(self.first, g, u)
        out -= _bincount(self.second, g, u)
        return out


class _Segments:
    """:meth:`TablePairs.differences` and its transpose on NumPy (gathers, or the sparse counts ``X``)."""

    def __init__(self, data: TablePairs) -> None:
        self.n_table = data.n_table
        segs = data.segments.detach().cpu().numpy()
        first = data.first.detach().cpu().numpy().astype(np.intp)
        second = data.second.detach().cpu().numpy().astype(np.intp)
        self.n_segments, self.length = segs.shape
        self.pairs = _PairDifferences(first, second, self.n_segments)
        self.columns = np.ascontiguousarray(segs.T).astype(np.intp)  # (L, U): one gather per position
        self.flat = segs.reshape(-1).astype(np.intp)
        self.padded = np.zeros(self.n_table + 1)
        self.x: sp.csr_matrix | None = None
        self.xt: sp.csr_matrix | None = None
        if data.uses_matrix:
            rows = np.repeat(np.arange(first.size), 2 * self.length)
            cols = np.concatenate([segs[first], segs[second]], axis=1).reshape(-1)
            sign = np.tile(np.repeat([1.0, -1.0], self.length), first.size)
            real = cols < self.n_table
            x = sp.csr_matrix((sign[real], (rows[real], cols[real])), shape=(first.size, self.n_table))
            x.sum_duplicates()
            self.x, self.xt = x, sp.csr_matrix(x.T)

    def differences(self, table: Array) -> Array:
        if self.x is not None:
            out: Array = self.x @ table
            return out
        pad = self.padded
        pad[: self.n_table] = table
        s = pad[self.columns[0]]
        for col in self.columns[1:]:
            s += pad[col]
        return self.pairs(s)

    def transpose(self, g: Array) -> Array:
        if self.xt is not None:
            out: Array = self.xt @ g
            return out
        g_seg = self.pairs.transpose(g)
        back = _bincount(self.flat, np.repeat(g_seg, self.length), self.n_table + 1)
        return back[: self.n_table]


class _Table:
    """A :class:`TabularScore` (r̂ or Â*) on :class:`TablePairs`."""

    def __init__(self, score: TabularScore, data: TablePairs) -> None:
        self.table = score.table.detach().numpy()
        self.mask = score.mask.detach().cpu().numpy()
        self.segments = _Segments(data)

    def __call__(self) -> tuple[Array, VJP]:
        mask = self.mask
        d = self.segments.differences((self.table * mask).reshape(-1))
        return d, lambda g: self.segments.transpose(g).reshape(mask.shape) * mask


def _numpy_transition(model: SuccessorFeatureRegret) -> tuple[Array | sp.csr_matrix, Array | sp.csr_matrix]:
    """``γ P − E`` (``(S·A, S)``, ``E`` the state of each row) and its transpose, from the model's torch ``P``."""
    s_count, a_count = model.n_states, model.n_actions
    p = model.transition.detach().cpu()
    if not p.is_sparse and s_count * a_count * s_count <= HOST_MAP_LIMIT:
        q = model.gamma * p.numpy() - np.repeat(np.eye(s_count), a_count, axis=0)
        return q, np.ascontiguousarray(q.T)
    if p.is_sparse:
        index, values = p.coalesce().indices().numpy(), p.coalesce().values().numpy()
        pm = sp.csr_matrix((values, (index[0], index[1])), shape=(s_count * a_count, s_count))
    else:
        pm = sp.csr_matrix(p.numpy())
    e = sp.kron(sp.eye(s_count), np.ones((a_count, 1)), format="csr")
    qs = sp.csr_matrix(model.gamma * pm - e)
    return qs, sp.csr_matrix(qs.T)


class _SuccessorFeatures:
    """:class:`SuccessorFeatureRegret` (linear or tabular r̂) on :class:`TablePairs`: the forward of
    ``_SuccessorFeatureVJP`` and its backward, on NumPy."""

    def __init__(self, model: SuccessorFeatureRegret, data: TablePairs) -> None:
        self.model = model
        self.segments = _Segments(data)
        self.q, self.qt = _numpy_transition(model)
        self.temperature = model.temperature
        reward = model.reward
        self.linear = isinstance(reward, LinearScore)
        self.param: Array
        self.phi: Array
        self.psi: Array
        self.mask: Array
        self.m: Array
        self.pol: Array
        self.pol_by_state: Array
        if isinstance(reward, LinearScore):
            assert model.psi_v is not None and reward.expected_features is not None
            self.param = reward.weights.detach().numpy()
            self.phi = reward.expected_features.detach().cpu().numpy()
            psi = model.psi_v.detach().cpu().numpy()
            self.psi = np.ascontiguousarray(psi.reshape(-1, psi.shape[-1]))
            self.n_policies = psi.shape[0]
        else:
            m, pol = model.successor_representation, model.policies
            assert m is not None and pol is not None
            self.param = reward.table.detach().numpy()
            self.mask = reward.mask.detach().cpu().numpy()
            self.m = m.detach().cpu().numpy()
            self.pol = pol.detach().cpu().numpy()
            self.pol_by_state = np.ascontiguousarray(self.pol.transpose(1, 0, 2))  # (S, P, A)
            self.n_policies = self.m.shape[0]
        self.states = np.arange(model.n_states)

    def _reward(self) -> Array:
        if self.linear:
            return self.phi @ self.param
        return (self.param * self.mask).reshape(-1)

    def _policy_values(self, r: Array) -> Array:
        if self.linear:
            return (self.psi @ self.param).reshape(self.n_policies, -1)
        r_pi = np.matmul(self.pol_by_state, r.reshape(self.pol.shape[1:])[:, :, None])  # (S, P, 1): R̂_π(s)
        v_pi: Array = np.matmul(self.m, r_pi[:, :, 0].T[:, :, None])[:, :, 0]
        return v_pi

    def __call__(self) -> tuple[Array, VJP]:
        r = self._reward()
        v_pi = self._policy_values(r)
        temp = self.temperature
        arg: NDArray[np.intp] | None = None
        dv: Array | None = None
        if temp == 0:
            arg = v_pi.argmax(axis=0)
            v = v_pi[arg, self.states]
        else:
            x = v_pi / temp
            x -= x.max(axis=0)
            e = np.zeros_like(x)  # exp only where it is not 0: exp's underflow path is ≈ 4× slower
            np.exp(x, out=e, where=x >= _UNDERFLOW)
            x = e
            x /= x.sum(axis=0)  # softmax weights W_π(s)
            v = (x * v_pi).sum(axis=0)
            dv = x + x * (v_pi - v) * (1.0 / temp)  # ∂Ṽ(s)/∂V^π(s)
        adv = r + self.q @ v
        d = self.segments.differences(adv)

        def vjp(g_d: Array) -> Array:
            g_adv = self.segments.transpose(g_d)
            g_v = self.qt @ g_adv
            return self._reward_gradient(g_adv, g_v, arg, dv)

        return d, vjp

    def _reward_gradient(
        self, g_adv: Array, g_v: Array, arg: NDArray[np.intp] | None, dv: Array | None
    ) -> Array:
        if self.linear:
            g_w: Array = g_adv @ self.phi
            if dv is None:
                assert arg is not None
                rows = arg * self.states.size + self.states
                g_w += g_v @ self.psi[rows]
            else:
                g_w += (dv * g_v).reshape(-1) @ self.psi
            return g_w
        if dv is None:
            assert arg is not None
            g_vpi = np.zeros((self.n_policies, self.states.size))
            g_vpi[arg, self.states] = g_v
        else:
            g_vpi = dv * g_v
        g_rpi: Array = np.matmul(g_vpi[:, None, :], self.m)[:, 0, :]  # Mᵀ g per policy, (P, S)
        g_r: Array = g_adv.reshape(self.mask.shape) + (self.pol * g_rpi[:, :, None]).sum(axis=0)
        g_r *= self.mask
        return g_r


Kernel = _LinearRows | _Table | _SuccessorFeatures


def host_kernel(score: ScoreModel, data: object) -> Kernel | None:
    """The host kernel of ``score`` on the statistics ``data``, or ``None`` (exact types only; CPU
    float64 parameters)."""
    params = list(score.parameters())
    if any(p.device.type != "cpu" or p.dtype != torch.float64 or not p.is_contiguous() for p in params):
        return None
    if type(score) is LinearScore and isinstance(data, FeaturePairs):
        return _LinearRows(score, data)
    if type(score) is TabularScore and isinstance(data, TablePairs) and data.n_table == score.table.numel():
        return _Table(score, data)
    if (
        type(score) is SuccessorFeatureRegret
        and type(score.reward) in (LinearScore, TabularScore)
        and isinstance(data, TablePairs)
        and data.n_table == score.n_states * score.n_actions
    ):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", sp.SparseEfficiencyWarning)
            return _SuccessorFeatures(score, data)
    return None
