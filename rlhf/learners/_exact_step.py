"""The exact regret learner's full-batch step on pair statistics, with fewer passes over the pairs.

At 1M pairs a step of :class:`~rlhf.learners.ExactRegretLearner` is dominated by work over the ``R``
distinct pairs (≈ 917k): two gathers of segment scores, the cross-entropy, the sigmoid and two
scatter-adds; the re-planning and everything per state or segment are small. This module computes
the same loss and gradient (to float round-off) with fewer of those passes:

* :class:`ExactStatisticsLabels` — the merged labels of :class:`TablePairs` (the same numbers as
  :class:`GroupedLabels`), whose loss and residual share one ``σ(z)`` and avoid the composite
  ``binary_cross_entropy_with_logits``: with ``c`` pairs of mean label ``ȳ`` per row,
  ``Σ c·BCE(z, ȳ) = Σ c·log(1 + e^{−|z|}) + ½ Σ c·|z| + Σ (c/2 − c ȳ)·z`` (``relu(z) = (z + |z|)/2``)
  and ``log(1 + e^{−|z|}) = −log max(σ(z), 1 − σ(z))``, whose sum over the rows is taken as the logs
  of products of 512 factors in ``[½, 1]`` (:func:`log_of_products`; a row of ``c`` pairs is a factor
  ``c`` times): one ``log`` per 512 rows, where a float64 ``log`` per row was ≈ 30 % of a step;
* :class:`ExactStatisticsVJP` — the forward of the exact score (one re-planning, the envelope
  gradient of :mod:`rlhf.learners._gradients`) writing the pairs' score differences into a buffer
  reused across steps, and its transpose by two ``scatter_add_`` (int64 indices) into separate sums;
* :func:`merge_reversed` — a pair ``(v, u)`` and a pair ``(u, v)`` are one row (``BCE(−z, 1 − y) =
  BCE(z, y)``): 917k → 853k rows for 1M random pairs on MDP_100;
* :func:`fast_statistics` — both of these from 65,536 distinct pairs on, the rows in an interleaved
  order (:func:`interleaved_order`): the statistics list pairs sorted by first segment, and a
  scatter-add into runs of one destination is a
  chain of dependent additions (≈ 3.8 ms for 917k rows, against ≈ 1 ms in an order whose consecutive
  rows have different destinations). Only the summation order changes (round-off).

``−log max(σ, 1 − σ)`` has an absolute error of order 1e−16 per pair (for ``|z| > 37`` it is 0
instead of ``e^{−|z|}``), i.e. float round-off of the mean loss. The tests compare loss and gradient
with the generic path.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch

from rlhf.learners._gradients import VJP
from rlhf.learners._pair_statistics import GroupedLabels, TablePairs
from rlhf.models import ExactRegret, LinearScore

__all__ = [
    "DENSE_MAP_LIMIT",
    "INTERLEAVE",
    "INTERLEAVE_MIN_ROWS",
    "PRODUCT_CHUNK",
    "ExactStatisticsLabels",
    "ExactStatisticsVJP",
    "extra_rows",
    "fast_statistics",
    "interleaved_order",
    "log_of_products",
    "merge_reversed",
]

DENSE_MAP_LIMIT = 1 << 20
"""Largest dense ``γ P − E`` (entries) kept for the step; above it the model's sparse products are used."""

INTERLEAVE = 64
"""Rows ``i, i + R/k, i + 2R/k, …`` of the sorted statistics become consecutive (k = this): see the module."""
INTERLEAVE_MIN_ROWS = 1 << 16
"""Fewer distinct pairs keep their sorted order (the scatter-adds are short; and a fit on few pairs stays
at the generic path's summation order, which Adam's per-coordinate scaling would amplify in a flat
direction of the loss: a 300-pair grid fit moved by 5e−6 relative with the order changed)."""


@dataclass(frozen=True, eq=False)
class ExactStatisticsLabels(GroupedLabels):
    """:class:`GroupedLabels` with a cheaper loss (same value to round-off); see the module."""

    half_minus_label: torch.Tensor = field(default_factory=lambda: torch.empty(0))
    """``(R,)``: ``c/2 − c ȳ`` per row (``c = 1`` where :attr:`counts` is ``None``)."""
    weighted_label: torch.Tensor = field(default_factory=lambda: torch.empty(0))
    """``(R,)``: ``c ȳ`` per row."""
    extra_rows: torch.Tensor | None = None
    """Row ``i`` listed ``c_i − 1`` times, ascending (:func:`extra_rows`); ``None``: counts not whole."""
    pair_flipped: torch.Tensor | None = None
    """``(N,)`` bool: the pair is its row's pair reversed (its logit is ``−z``; :func:`merge_reversed`)."""
    tie_correct: torch.Tensor | None = None
    """``(R,)``: pairs of the row labelled < 0.5 in their own order — those :meth:`accuracy` counts as
    right at ``z = 0``, as for unmerged rows (``None``: :attr:`preferred_second`)."""

    @classmethod
    def from_labels(cls, labels: GroupedLabels) -> ExactStatisticsLabels:
        c = labels.counts
        cy = labels.label_means if c is None else labels.label_means * c
        half = (0.5 if c is None else 0.5 * c) - cy
        return cls(
            labels.label_means,
            labels.counts,
            labels.preferred_first,
            labels.preferred_second,
            labels.pair_rows,
            labels.n_pairs,
            half_minus_label=half,
            weighted_label=cy,
            extra_rows=extra_rows(c, labels.label_means.device),
        )

    _last: dict[str, torch.Tensor] = field(default_factory=dict, init=False, repr=False)
    """The last ``z`` given to :meth:`loss` and its ``σ(z)``, which :meth:`residual` of the same ``z``
    reuses (a step asks for both)."""
    _buffers: dict[str, torch.Tensor] = field(default_factory=dict, init=False, repr=False)
    """``(R,)`` work buffers reused across steps (``σ(z)``, a temporary, the residual) and ``−c ȳ``."""

    def _buffer(self, name: str, like: torch.Tensor, dtype_of: torch.Tensor | None = None) -> torch.Tensor:
        """A reused work tensor of ``like``'s shape (and ``dtype_of``'s dtype, default ``like``'s)."""
        ref = like if dtype_of is None else dtype_of
        buf = self._buffers.get(name)
        if buf is None or buf.shape != like.shape or buf.dtype != ref.dtype or buf.device != ref.device:
            buf = self._buffers[name] = torch.empty(like.shape, dtype=ref.dtype, device=ref.device)
        return buf

    def _weighted_sum(self, x: torch.Tensor) -> torch.Tensor:
        return x.sum() if self.counts is None else torch.dot(self.counts, x)

    def loss(self, z: torch.Tensor) -> torch.Tensor:
        if z.requires_grad:  # autograd: the buffers below are written in place
            return super().loss(z)
        p = torch.sigmoid(z, out=self._buffer("sigmoid", z))
        self._last.update(z=z, sigmoid=p)
        t = torch.abs(z, out=self._buffer("temp", z))
        total = 0.5 * self._weighted_sum(t) + torch.dot(self.half_minus_label, z)
        torch.sub(z.new_ones(()), p, out=t)
        m = torch.maximum(p, t, out=t)  # σ(|z|) = 1 / (1 + exp(−|z|)), in [½, 1]
        return (total - self._weighted_log_sum(m)) / self.n_pairs

    def _weighted_log_sum(self, m: torch.Tensor) -> torch.Tensor:
        """``Σ c · log m`` for ``m`` in ``[½, 1]`` as logs of products (:func:`log_of_products`): every row
        once, then again for each of its ``c − 1`` further pairs (:attr:`extra_rows`)."""
        extra = self.extra_rows
        if extra is None:  # counts that are not whole numbers
            return torch.dot(self.counts, torch.log(m)) if self.counts is not None else torch.log(m).sum()
        total = log_of_products(m)
        if extra.numel():
            repeated = torch.index_select(m, 0, extra, out=self._buffer("extra", extra, m))
            total = total + log_of_products(repeated)
        return total

    def accuracy(self, z: torch.Tensor) -> float:
        if self.tie_correct is None:
            return super().accuracy(z)
        decided = float(self.preferred_first.sum() + self.preferred_second.sum())
        if decided == 0:
            return float("nan")
        right = (
            torch.dot(self.preferred_first, (z > 0).double())
            + torch.dot(self.preferred_second, (z < 0).double())
            + torch.dot(self.tie_correct, (z == 0).double())
        )
        return float(right) / decided

    def per_pair(self, z: torch.Tensor) -> torch.Tensor:
        out = z[self.pair_rows]
        return out if self.pair_flipped is None else torch.where(self.pair_flipped, -out, out)

    def residual(self, z: torch.Tensor) -> torch.Tensor:
        """As :class:`GroupedLabels`, in a buffer that the next call overwrites."""
        last = self._last
        p = last["sigmoid"] if last.get("z") is z else torch.sigmoid(z)
        last.clear()
        r = self._buffer("residual", z)  # a fresh tensor each call would fault in new pages
        if self.counts is None:
            return torch.sub(p, self.weighted_label, out=r)
        neg = self._buffers.get("minus_weighted_label")
        if neg is None:
            neg = self._buffers["minus_weighted_label"] = -self.weighted_label
        return torch.addcmul(neg, p, self.counts, out=r)  # c·σ(z) − c ȳ in one pass

    def permuted(self, order: torch.Tensor) -> ExactStatisticsLabels:
        """The same labels with row ``i`` the old row ``order[i]`` (pairs' rows renumbered)."""
        inverse = torch.empty_like(order)
        inverse[order] = torch.arange(order.shape[0], device=order.device)
        c = self.counts
        return ExactStatisticsLabels(
            self.label_means[order],
            None if c is None else c[order],
            self.preferred_first[order],
            self.preferred_second[order],
            inverse[self.pair_rows.long()].to(self.pair_rows.dtype),
            self.n_pairs,
            half_minus_label=self.half_minus_label[order],
            weighted_label=self.weighted_label[order],
            extra_rows=extra_rows(None if c is None else c[order], order.device),
            pair_flipped=self.pair_flipped,
            tie_correct=None if self.tie_correct is None else self.tie_correct[order],
        )


class ExactStatisticsVJP:
    """:class:`~rlhf.learners._gradients.ScoreVJP` of an :class:`~rlhf.models.ExactRegret` with a linear
    r̂ on :class:`TablePairs` that gather segment scores (full batch): ``d = s[first] − s[second]`` with
    ``s`` the segments' sums of ``Â = r̂ + (γ P − E) V*`` and ``V* = ψ^{π*} w`` (envelope theorem)."""

    def __init__(self, model: ExactRegret, stats: TablePairs) -> None:
        reward = model.reward
        if not isinstance(reward, LinearScore) or reward.expected_features is None:
            raise ValueError("ExactStatisticsVJP: needs a linear r̂ with the MDP's expected features")
        if stats.uses_matrix:
            raise ValueError("ExactStatisticsVJP: for statistics that gather segment scores")
        self.model, self.stats, self.phi = model, stats, reward.expected_features
        self.reward = reward
        s_count, a_count = model.n_states, model.n_actions
        self.q: torch.Tensor | None = None
        self.qt: torch.Tensor | None = None
        if not model.sparse_transitions and s_count * a_count * s_count <= DENSE_MAP_LIMIT:
            e = torch.eye(s_count, dtype=torch.float64, device=model.device).repeat_interleave(a_count, 0)
            self.q = model.gamma * model.transition - e
            self.qt = self.q.T.contiguous()
        r_count = int(stats.first.shape[0])
        self._d = torch.empty(r_count, dtype=torch.float64, device=model.device)
        self._other = torch.empty_like(self._d)
        self._first, self._second = stats.first.long(), stats.second.long()  # scatter_add_ needs int64
        self._flat_segments = stats.segments.reshape(-1)

    def _advantage(self, r: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        if self.q is not None:
            return torch.addmv(r, self.q, v)
        m = self.model
        return r + m.gamma * m.expected_next(v) - v.repeat_interleave(m.n_actions)

    def _value_gradient(self, g_adv: torch.Tensor) -> torch.Tensor:
        if self.qt is not None:
            return torch.mv(self.qt, g_adv)
        m = self.model
        return m.gamma * m.expected_next_transpose(g_adv) - g_adv.reshape(m.n_states, m.n_actions).sum(1)

    def __call__(self, rows: torch.Tensor | None) -> tuple[torch.Tensor, VJP]:
        if rows is not None:
            raise ValueError("pair statistics: full batch only (rows must be None)")
        model, stats = self.model, self.stats
        w = self.reward.weights
        r = torch.mv(self.phi, w)
        plan = model.replan(r)
        adv = self._advantage(r, torch.mv(plan.basis, w))
        s = stats.segment_scores(adv)
        d = torch.index_select(s, 0, stats.first, out=self._d)  # int32 indices: fewer bytes to read
        d.sub_(torch.index_select(s, 0, stats.second, out=self._other))
        basis = plan.basis
        width = stats.segments.shape[1]
        n_table = stats.n_table

        def vjp(g_d: torch.Tensor) -> torch.Tensor:
            u = stats.n_segments
            g_seg = g_d.new_zeros(u).scatter_add_(0, self._first, g_d)
            g_seg.sub_(g_d.new_zeros(u).scatter_add_(0, self._second, g_d))
            g_adv = g_d.new_zeros(n_table + 1).index_add_(
                0, self._flat_segments, g_seg.repeat_interleave(width)
            )[:n_table]
            return torch.addmv(self.phi.T @ g_adv, basis.T, self._value_gradient(g_adv))

        return d, vjp


PRODUCT_CHUNK = 512
"""Factors per product in :func:`log_of_products`: ``2^−512 ≈ 7e−155`` is far from float64's smallest
normal number, so no product of factors in ``[½, 1]`` underflows."""


def extra_rows(counts: torch.Tensor | None, device: torch.device | str) -> torch.Tensor | None:
    """``(Σ (c − 1),)`` int64: row ``i`` repeated ``counts[i] − 1`` times, ascending (empty for ``None``:
    one pair a row); ``None`` where a count is not a whole number ≥ 1."""
    if counts is None:
        return torch.empty(0, dtype=torch.int64, device=device)
    if bool(((counts != torch.round(counts)) | (counts < 1)).any()):
        return None
    return torch.repeat_interleave(torch.arange(counts.shape[0], device=counts.device), (counts - 1).long())


def log_of_products(m: torch.Tensor, chunk: int = PRODUCT_CHUNK) -> torch.Tensor:
    """``Σ log m`` for a 1-D ``m`` with entries in ``[½, 1]``: the sum of the logs of products of ``chunk``
    consecutive entries — one ``log`` per ``chunk`` entries instead of one each (the products are
    exact to a relative ``chunk · 2^−53``, the same order as the round-off of summing the logs; NaN
    propagates)."""
    n = int(m.shape[0])
    full = n - n % chunk
    total = torch.prod(m[:full].view(-1, chunk), dim=1).log_().sum()
    if full < n:
        total = total + torch.prod(m[full:]).log()
    return total


def interleaved_order(n_rows: int, k: int = INTERLEAVE) -> torch.Tensor:
    """``(n_rows,)`` int64: the permutation listing rows ``0, m, 2m, …, 1, m + 1, …`` (``m = ⌈n/k⌉``),
    i.e. row ``i`` of the sorted order goes to ``(i mod m)·k + i // m`` — consecutive rows come from
    ``k`` far-apart stretches (deterministic)."""
    m = -(-n_rows // max(1, k))
    idx = torch.arange(n_rows)
    return torch.argsort((idx % m) * (n_rows + 1) + idx // m)


def merge_reversed(stats: TablePairs) -> TablePairs:
    """``stats`` with each distinct pair listed once as (lower, higher) segment number: the rows of
    ``(u, v)`` and ``(v, u)`` merged, a reversed pair's label ``y`` counted as ``1 − y`` (its logit is
    ``−z``, and ``BCE(−z, 1 − y) = BCE(z, y)``). The same loss and gradient to round-off; per-pair
    logits and accuracy as before (:attr:`ExactStatisticsLabels.pair_flipped`, ``tie_correct``).
    Rows in ascending (lower, higher) order; labels :class:`ExactStatisticsLabels`."""
    labels = stats.labels
    first, second = stats.first.long(), stats.second.long()
    u = stats.n_segments
    flipped = first > second
    key = torch.where(flipped, second * u + first, first * u + second)
    uniq, row = torch.unique(key, sorted=True, return_inverse=True)
    n_rows = int(uniq.shape[0])
    c = labels.counts if labels.counts is not None else torch.ones_like(labels.label_means)
    cy = labels.label_means * c

    def merged(x: torch.Tensor) -> torch.Tensor:
        return x.new_zeros(n_rows).index_add_(0, row, x)

    counts = merged(c)
    means = merged(torch.where(flipped, c - cy, cy)) / counts
    pf, ps = labels.preferred_first, labels.preferred_second
    grouped = GroupedLabels(
        means,
        None if bool((counts == 1.0).all()) else counts,
        merged(torch.where(flipped, ps, pf)),
        merged(torch.where(flipped, pf, ps)),
        row[labels.pair_rows.long()].to(labels.pair_rows.dtype),
        labels.n_pairs,
    )
    fast = ExactStatisticsLabels.from_labels(grouped)
    fast = replace(fast, pair_flipped=flipped[labels.pair_rows.long()], tie_correct=merged(ps))
    dtype = stats.first.dtype
    return replace(stats, first=(uniq // u).to(dtype), second=(uniq % u).to(dtype), labels=fast)


def fast_statistics(stats: TablePairs, min_rows: int = INTERLEAVE_MIN_ROWS) -> TablePairs:
    """``stats`` with :class:`ExactStatisticsLabels` (the same pairs and labels); from ``min_rows`` rows
    on, reversed pairs merged (:func:`merge_reversed`: ≈ 7 % fewer rows for 1M random pairs) and the
    rows in :func:`interleaved_order` (the loss and gradient are the same up to summation order)."""
    if isinstance(stats.labels, ExactStatisticsLabels):
        return stats
    n_rows = int(stats.first.shape[0])
    if n_rows < min_rows:
        return replace(stats, labels=ExactStatisticsLabels.from_labels(stats.labels))
    stats = merge_reversed(stats)
    assert isinstance(stats.labels, ExactStatisticsLabels)
    order = interleaved_order(int(stats.first.shape[0])).to(stats.first.device)
    labels = stats.labels.permuted(order)
    return replace(stats, first=stats.first[order], second=stats.second[order], labels=labels)
