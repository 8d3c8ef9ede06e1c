"""Sufficient statistics of a preference dataset: what the full-batch loss of Eq. 1 reads, built once.

Every model with a hand-derived gradient (:mod:`rlhf.learners._gradients`) scores a pair by a linear
function of a small vector, so a dataset reduces to the distinct rows of that function:

* **a flat table** ``t (S·A,)`` — a :class:`~rlhf.models.TabularScore` (r̂ or Â*) and both regret
  models, whose table is ``Â_r̂ = r̂ + γ P V̂ − V̂`` (the exact model's ``V̂ = V*_r̂`` re-planned): a
  segment scores ``Σ_t t[s_t·A + a_t]`` over its real transitions, a function of the multiset of its
  ``(s, a)`` indices alone. :class:`TablePairs` holds the distinct segments ``(U, L)`` (sorted
  indices; a transition from the absorbing state points at an extra zero entry ``S·A``) and every
  distinct pair as two segment numbers. A logit is then ``s[i] − s[j]`` with ``s (U,)`` the segment
  scores: one step costs ``O(U·L)`` for ``s`` and ``O(R)`` gathers for the ``R`` distinct pairs,
  without an ``(N, 2L)`` index or sparse ``(N, S·A)`` count matrix (1M pairs of 3-step segments on a
  50-state board have ≈ 3,100 distinct segments and ≈ 930k distinct pairs);
* **the realised features** ``Φ(σ) (K,)`` — a :class:`~rlhf.models.LinearScore` under partial return
  (Eq. 2) —: the logit is ``ΔΦ·w``, so :class:`FeaturePairs` holds the distinct rows of ``ΔΦ`` (a
  few thousand for 1M pairs).

Pairs with the same row are merged (:class:`GroupedLabels`): with ``c`` pairs of mean label ``ȳ`` per
row, ``Σ_pairs BCE(z, y) = Σ_rows c·BCE(z, ȳ)`` and ``Σ_pairs (σ(z) − y) = c·(σ(z) − ȳ)``, so loss and
gradient are those of the pairs exactly (to float round-off). :class:`PairLabels` is the same
interface over per-pair labels (a :class:`~rlhf.models.PairBatch`).

The builders read the dataset's integer arrays directly (segment keys in one ``int64`` each where the
index range allows, features in chunks), so no per-pair float tensors exist at any time.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray

from rlhf.models import (
    ExactRegret,
    LinearScore,
    PairBatch,
    PreferenceData,
    ScoreModel,
    SuccessorFeatureRegret,
    TabularScore,
)
from rlhf.models.batch import check_preference_data, follows_dynamics, realised_features
from rlhf.segments import Segments
from rlhf.types import MDPArrays

__all__ = [
    "FEATURE_CHUNK",
    "GATHER_REPEATS",
    "FeaturePairs",
    "GroupedLabels",
    "PairLabels",
    "PairStatistics",
    "TablePairs",
    "Targets",
    "feature_pairs",
    "pair_statistics",
    "supports_statistics",
    "table_pairs",
    "training_data",
    "training_targets",
]

FEATURE_CHUNK = 1 << 16
"""Pairs per chunk when the realised feature differences are summed (bounds the temporary arrays)."""

GATHER_REPEATS = 4
"""A :class:`TablePairs` gathers segment scores instead of multiplying by the sparse signed counts ``X``
when its distinct pairs number at least this many per distinct segment (``R ≥ 4 U``; default of
:func:`table_pairs`). Measured with the Â* learner (1000 Adam steps, lr 2, generated board 0, noiseless
regret labels, one thread, alternating, 2026-12-23): ``X`` is 1.9× faster at 3,000 pairs (``R ≈ U``),
the two are equal at 10,000 (``R ≈ 2.4 U``) and the gathers 1.5× faster at 100,000 (``R ≈ 24 U``); the
gathers' memory is ``O(R)`` where ``X`` holds ``2L`` entries per pair."""


class Targets(Protocol):
    """The labels a loss reads, per pair or merged per distinct row: Eq. 1 and its ``∂/∂z``."""

    @property
    def n_pairs(self) -> int: ...

    def loss(self, z: torch.Tensor) -> torch.Tensor:
        """Mean cross-entropy over the pairs of logits ``z`` (one per row)."""
        ...

    def residual(self, z: torch.Tensor) -> torch.Tensor:
        """``Σ`` over each row's pairs of ``σ(z) − y`` (``n_pairs · ∂ loss / ∂z``)."""
        ...

    def accuracy(self, z: torch.Tensor) -> float:
        """Fraction of non-tied labels (≠ 0.5) whose preferred segment the logit prefers."""
        ...

    def per_pair(self, z: torch.Tensor) -> torch.Tensor:
        """``(n_pairs,)``: the logit of every pair, in dataset order."""
        ...

    def subset(self, rows: torch.Tensor | None) -> Targets:
        """The targets of the pairs ``rows`` (a minibatch; ``None`` = all)."""
        ...


@dataclass(frozen=True, eq=False)
class PairLabels:
    """:class:`Targets` over one label per pair (``labels (N,)``)."""

    labels: torch.Tensor

    @property
    def n_pairs(self) -> int:
        return int(self.labels.shape[0])

    def subset(self, rows: torch.Tensor | None) -> PairLabels:
        return self if rows is None else PairLabels(self.labels[rows])

    def loss(self, z: torch.Tensor) -> torch.Tensor:
        return F.binary_cross_entropy_with_logits(z, self.labels)

    def residual(self, z: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(z).sub_(self.labels)

    def accuracy(self, z: torch.Tensor) -> float:
        decided = self.labels != 0.5
        if not bool(decided.any()):
            return float("nan")
        correct = (z[decided] > 0) == (self.labels[decided] > 0.5)
        return float(correct.double().mean())

    def per_pair(self, z: torch.Tensor) -> torch.Tensor:
        return z


@dataclass(frozen=True, eq=False)
class GroupedLabels:
    """:class:`Targets` over distinct rows: ``counts`` pairs of mean label ``label_means`` per row."""

    label_means: torch.Tensor
    """``(R,)`` float64: the mean label of each row's pairs."""
    counts: torch.Tensor | None
    """``(R,)`` float64 pairs per row; ``None`` where every row is one pair."""
    preferred_first: torch.Tensor
    """``(R,)`` float64: pairs of the row labelled > 0.5."""
    preferred_second: torch.Tensor
    """``(R,)`` float64: pairs of the row labelled < 0.5."""
    pair_rows: torch.Tensor
    """``(N,)`` the row of every pair, in dataset order."""
    n_pairs: int

    @classmethod
    def from_rows(
        cls, rows: NDArray[np.int64], labels: NDArray[np.float64], device: torch.device | str
    ) -> GroupedLabels:
        """Labels of the pairs merged by ``rows (N,)``, every pair's row number in ``[0, R)`` (all used)."""
        n_rows = int(rows.max()) + 1
        counts: NDArray[np.float64] = np.bincount(rows, minlength=n_rows).astype(np.float64)
        means = np.bincount(rows, weights=labels, minlength=n_rows) / counts  # a row of one pair: its label

        def tensor(a: NDArray[Any]) -> torch.Tensor:
            return torch.as_tensor(a, dtype=torch.float64, device=device)

        index_dtype = _index_dtype(n_rows)
        return cls(
            tensor(means),
            None if bool(np.all(counts == 1.0)) else tensor(counts),
            tensor(np.bincount(rows, weights=labels > 0.5, minlength=n_rows)),
            tensor(np.bincount(rows, weights=labels < 0.5, minlength=n_rows)),
            torch.as_tensor(rows.astype(index_dtype), device=device),
            int(rows.shape[0]),
        )

    @property
    def n_rows(self) -> int:
        return int(self.label_means.shape[0])

    def loss(self, z: torch.Tensor) -> torch.Tensor:
        total = F.binary_cross_entropy_with_logits(z, self.label_means, weight=self.counts, reduction="sum")
        return total / self.n_pairs

    def residual(self, z: torch.Tensor) -> torch.Tensor:
        r = torch.sigmoid(z).sub_(self.label_means)
        return r if self.counts is None else r.mul_(self.counts)

    def accuracy(self, z: torch.Tensor) -> float:
        decided = float(self.preferred_first.sum() + self.preferred_second.sum())
        if decided == 0:
            return float("nan")
        pos = z > 0
        right = torch.dot(self.preferred_first, pos.double()) + torch.dot(
            self.preferred_second, (~pos).double()
        )
        return float(right) / decided

    def per_pair(self, z: torch.Tensor) -> torch.Tensor:
        return z[self.pair_rows]

    def subset(self, rows: torch.Tensor | None) -> GroupedLabels:
        if rows is not None:
            raise ValueError("pair statistics: full batch only (rows must be None)")
        return self


@dataclass(frozen=True, eq=False)
class TablePairs:
    """Distinct pairs of distinct segments, for a score that is a flat ``(S·A,)`` table."""

    segments: torch.Tensor
    """``(U, L)`` int64: each distinct segment's sorted ``s·A + a`` indices (``n_table`` = absorbing, 0)."""
    first: torch.Tensor
    """``(R,)``: the first segment of every distinct pair (a row of :attr:`segments`)."""
    second: torch.Tensor
    """``(R,)``: its second segment."""
    labels: GroupedLabels
    n_table: int
    """``S·A``."""
    uses_matrix: bool = False
    """Multiply by the sparse signed counts ``X (R, S·A)`` (few pairs: two products a step beat the
    gathers), else gather segment scores (no ``(R, S·A)`` matrix: memory ``O(R)``)."""
    _memo: dict[str, torch.Tensor] = field(default_factory=dict, init=False, repr=False)

    def __len__(self) -> int:
        return self.labels.n_pairs

    @property
    def n_segments(self) -> int:
        return int(self.segments.shape[0])

    def segment_scores(self, table: torch.Tensor) -> torch.Tensor:
        """``(U,)``: ``Σ_t table[s_t·A + a_t]`` of every distinct segment (absorbing transitions count 0)."""
        padded = torch.cat([table, table.new_zeros(1)])
        return padded[self.segments].sum(dim=1)

    def _matrices(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``X (R, S·A)`` signed counts of the distinct pairs and ``Xᵀ``, sparse CSR (built once)."""
        if "x" not in self._memo:
            width = self.segments.shape[1]
            cols = torch.cat([self.segments[self.first.long()], self.segments[self.second.long()]], dim=1)
            rows = torch.arange(cols.shape[0], device=cols.device).repeat_interleave(2 * width)
            sign = torch.cat([torch.ones(width), -torch.ones(width)]).to(torch.float64).repeat(cols.shape[0])
            real = cols.reshape(-1) < self.n_table
            index = torch.stack([rows[real], cols.reshape(-1)[real]])
            shape = (cols.shape[0], self.n_table)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # "sparse CSR support is in beta"
                coo = torch.sparse_coo_tensor(index, sign.to(cols.device)[real], shape, dtype=torch.float64)
                self._memo["x"] = coo.coalesce().to_sparse_csr()
                self._memo["xt"] = coo.t().coalesce().to_sparse_csr()
        return self._memo["x"], self._memo["xt"]

    def differences(self, table: torch.Tensor) -> torch.Tensor:
        """``(R,)``: ``score(first) − score(second)`` of every distinct pair for the flat table."""
        if self.uses_matrix:
            return torch.mv(self._matrices()[0], table)
        s = self.segment_scores(table)
        return torch.index_select(s, 0, self.first) - torch.index_select(s, 0, self.second)

    def differences_transpose(self, g: torch.Tensor) -> torch.Tensor:
        """``(S·A,)``: the transpose of :meth:`differences` applied to ``g (R,)``."""
        if self.uses_matrix:
            return torch.mv(self._matrices()[1], g)
        u = self.n_segments
        g_seg = g.new_zeros(u).index_add_(0, self.first, g).index_add_(0, self.second, g, alpha=-1.0)
        width = self.segments.shape[1]
        out = g.new_zeros(self.n_table + 1).index_add_(
            0, self.segments.reshape(-1), g_seg.repeat_interleave(width)
        )
        return out[: self.n_table]


@dataclass(frozen=True, eq=False)
class FeaturePairs:
    """The distinct rows of ``ΔΦ = Φ(first) − Φ(second)`` (realised features), for a linear score."""

    rows: torch.Tensor
    """``(R, K)`` float64."""
    labels: GroupedLabels

    def __len__(self) -> int:
        return self.labels.n_pairs


PairStatistics = TablePairs | FeaturePairs


def training_targets(data: PairBatch | PairStatistics) -> PairLabels | GroupedLabels:
    """The :class:`Targets` of pairs (one label each) or of their statistics (merged rows)."""
    return PairLabels(data.labels) if isinstance(data, PairBatch) else data.labels


def _index_dtype(bound: int) -> type[np.signedinteger]:
    return np.int32 if bound < np.iinfo(np.int32).max else np.int64


def _unique_rows(rows: NDArray[np.generic]) -> tuple[NDArray[np.generic], NDArray[np.int64]]:
    """The distinct rows of a 2-D array (byte-wise) and the row number of each input row."""
    rows = np.ascontiguousarray(rows)
    keys = rows.view(np.dtype((np.void, rows.dtype.itemsize * rows.shape[1]))).reshape(-1)
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    return rows[first], inverse.reshape(-1).astype(np.int64)


def _transition_index(
    segments: Segments, n_actions: int, terminal_mask: NDArray[np.bool_], absorbing: int
) -> NDArray[np.int64]:
    """``(N, L)``: ``s·A + a`` of every transition in time order, ``absorbing`` from a terminal state."""
    idx = segments.states[:, :-1] * n_actions + segments.actions
    idx[terminal_mask[segments.states[:, :-1]]] = absorbing
    return idx


def _segment_index(
    segments: Segments, n_actions: int, terminal_mask: NDArray[np.bool_], absorbing: int
) -> NDArray[np.int64]:
    idx = _transition_index(segments, n_actions, terminal_mask, absorbing)
    idx.sort(axis=1)
    return idx


DENSE_KEYS = 8
"""Keys whose range is at most this many times their number are made distinct by a dense table, not a sort."""


def _unique_keys(key: NDArray[np.int64], bound: int) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """``np.unique(key, return_inverse=True)`` for keys in ``[0, bound)``: by a dense table when the range
    is small (no sort), else by sorting."""
    if bound <= DENSE_KEYS * key.size:
        present = np.zeros(bound, dtype=bool)
        present[key] = True
        uniq = np.flatnonzero(present)
        number = np.zeros(bound, dtype=_index_dtype(uniq.size))
        number[uniq] = np.arange(uniq.size)
        return uniq.astype(np.int64), number[key].astype(np.int64)
    uniq, inverse = np.unique(key, return_inverse=True)
    return uniq, inverse.reshape(-1).astype(np.int64)


def _distinct_segments(idx: NDArray[np.int64], base: int) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """The distinct rows of ``idx (M, L)`` (entries in ``[0, base)``) and each row's number."""
    length = idx.shape[1]
    if length * np.log2(base) < 62:  # one int64 key per segment
        key = np.zeros(idx.shape[0], dtype=np.int64)
        for t in range(length):
            key *= base
            key += idx[:, t]
        uniq, inverse = _unique_keys(key, base**length)
        rows = np.empty((uniq.size, length), dtype=np.int64)
        for t in range(length - 1, -1, -1):
            rows[:, t] = uniq % base
            uniq //= base
        return rows, inverse
    return _unique_rows(idx)  # type: ignore[return-value]


def table_pairs(
    dataset: PreferenceData,
    n_states: int,
    n_actions: int,
    terminal_mask: NDArray[np.bool_],
    device: torch.device | str = "cpu",
    use_matrix: bool | None = None,
) -> TablePairs:
    """The :class:`TablePairs` of a dataset on a tabular MDP (``use_matrix``: multiply by the sparse
    ``X``, or gather segment scores; ``None``: gathers from :data:`GATHER_REPEATS` pairs per segment).

    Raises:
        TypeError, ValueError: as :meth:`rlhf.models.PairBatch.from_dataset` (bad data, indices out of range).
    """
    first, second, labels = check_preference_data(dataset)
    first.check_mdp(n_states, n_actions)
    second.check_mdp(n_states, n_actions)
    n = len(first)
    n_table = n_states * n_actions
    term = np.asarray(terminal_mask, dtype=bool)
    idx = np.concatenate(
        [_segment_index(first, n_actions, term, n_table), _segment_index(second, n_actions, term, n_table)]
    )
    segs, seg_of = _distinct_segments(idx, n_table + 1)
    del idx
    u = segs.shape[0]
    key = seg_of[:n] * u + seg_of[n:]
    del seg_of
    pairs, rows = _unique_keys(key, u * u)
    dtype = _index_dtype(u)
    return TablePairs(
        torch.as_tensor(segs, device=device),
        torch.as_tensor((pairs // u).astype(dtype), device=device),
        torch.as_tensor((pairs % u).astype(dtype), device=device),
        GroupedLabels.from_rows(rows, labels, device),
        n_table,
        pairs.size < GATHER_REPEATS * u if use_matrix is None else use_matrix,
    )


def _feature_sums(
    mdp: MDPArrays, states: NDArray[np.int64], actions: NDArray[np.int64]
) -> NDArray[np.float64]:
    s, s2 = states[:, :-1], states[:, 1:]
    mask = ~mdp.terminal_mask[s]
    phi = realised_features(mdp, s, actions, s2, mask)
    out: NDArray[np.float64] = (phi * mask[..., None]).sum(axis=1)
    return out


def _follows_dynamics(mdp: MDPArrays, segments: Segments) -> bool:
    s = segments.states[:, :-1]
    return follows_dynamics(mdp, s, segments.actions, segments.states[:, 1:], ~mdp.terminal_mask[s])


def _feature_pairs_by_segments(
    first: Segments, second: Segments, labels: NDArray[np.float64], mdp: MDPArrays, device: torch.device | str
) -> FeaturePairs:
    """:func:`feature_pairs` where the realised features are the expected ones (deterministic dynamics):
    ``Φ`` once per distinct segment (its transitions in time order, the same sums as per pair), then
    per distinct pair of distinct ``Φ`` rows — the same rows, order and labels as the chunked path."""
    n, n_table = len(first), mdp.n_states * mdp.n_actions
    term = mdp.terminal_mask
    idx = np.concatenate([
        _transition_index(first, mdp.n_actions, term, n_table),
        _transition_index(second, mdp.n_actions, term, n_table),
    ])  # fmt: skip
    segs, seg_of = _distinct_segments(idx, n_table + 1)
    del idx
    flat = mdp.expected_features.reshape(n_table, -1)
    phi = np.concatenate([flat, np.zeros((1, flat.shape[1]))])
    classes, class_of = _unique_rows(phi[segs].sum(axis=1))
    c = classes.shape[0]
    keys, rows = _unique_keys(class_of[seg_of[:n]] * c + class_of[seg_of[n:]], c * c)
    d = classes[keys // c] - classes[keys % c]
    d += 0.0  # −0.0 and 0.0 are one row
    distinct, merged = _unique_rows(d)
    return FeaturePairs(
        torch.as_tensor(distinct, dtype=torch.float64, device=device),
        GroupedLabels.from_rows(merged[rows], labels, device),
    )


def feature_pairs(
    dataset: PreferenceData,
    mdp: MDPArrays,
    device: torch.device | str = "cpu",
    chunk: int = FEATURE_CHUNK,
    by_segments: bool | None = None,
) -> FeaturePairs:
    """The :class:`FeaturePairs` of a dataset: ``ΔΦ`` summed ``chunk`` pairs at a time and merged, or —
    ``by_segments`` (``None``: where the MDP is deterministic and the segments follow it) — from ``Φ``
    of the distinct segments (the same result; no per-pair float arrays).

    Raises:
        TypeError, ValueError: as :meth:`rlhf.models.PairBatch.from_dataset`, or ``by_segments=True``
            where the realised features are not the expected ones.
    """
    first, second, labels = check_preference_data(dataset)
    first.check_mdp(mdp.n_states, mdp.n_actions)
    second.check_mdp(mdp.n_states, mdp.n_actions)
    n = len(first)
    if by_segments is not False:
        exact = _follows_dynamics(mdp, first) and _follows_dynamics(mdp, second)
        if by_segments and not exact:
            raise ValueError(
                "feature_pairs: by_segments=True needs a deterministic MDP whose segments follow its dynamics"
            )
        if exact:
            return _feature_pairs_by_segments(first, second, labels, mdp, device)
    parts: list[NDArray[np.float64]] = []
    local: list[NDArray[np.int64]] = []
    for lo in range(0, n, chunk):
        hi = min(n, lo + chunk)
        d = _feature_sums(mdp, first.states[lo:hi], first.actions[lo:hi])
        d -= _feature_sums(mdp, second.states[lo:hi], second.actions[lo:hi])
        d += 0.0  # −0.0 and 0.0 are one row
        rows, inverse = _unique_rows(d)
        parts.append(rows)  # type: ignore[arg-type]
        local.append(inverse)
    distinct, merged = _unique_rows(np.concatenate(parts))
    offsets = np.cumsum([0] + [p.shape[0] for p in parts[:-1]])
    pair_rows = np.concatenate([merged[o + inv] for o, inv in zip(offsets, local)])
    return FeaturePairs(
        torch.as_tensor(distinct, dtype=torch.float64, device=device),
        GroupedLabels.from_rows(pair_rows, labels, device),
    )


def supports_statistics(score: ScoreModel) -> bool:
    """Whether the hand-derived gradient of ``score`` runs on :func:`pair_statistics` (exact types only:
    a subclass may change the forward)."""
    if type(score) in (LinearScore, TabularScore):
        return True
    if isinstance(score, (SuccessorFeatureRegret, ExactRegret)) and type(score) in (
        SuccessorFeatureRegret,
        ExactRegret,
    ):
        return type(score.reward) in (LinearScore, TabularScore)
    return False


def pair_statistics(
    score: ScoreModel, dataset: PreferenceData, mdp: MDPArrays, device: torch.device | str
) -> PairStatistics:
    """The statistics ``score`` reads (:class:`FeaturePairs` for a linear score under partial return,
    :class:`TablePairs` for a table or a regret model).

    Raises:
        ValueError: a score without them (see :func:`supports_statistics`), or bad data.
    """
    if not supports_statistics(score):
        raise ValueError(f"pair_statistics: {type(score).__name__} has no sufficient statistics")
    if type(score) is LinearScore:
        return feature_pairs(dataset, mdp, device)
    return table_pairs(dataset, mdp.n_states, mdp.n_actions, mdp.terminal_mask, device)


def training_data(
    score: ScoreModel, dataset: PreferenceData, mdp: MDPArrays, device: torch.device | str, statistics: bool
) -> PairBatch | PairStatistics:
    """:func:`pair_statistics` if ``statistics`` is wanted and ``score`` reads them, else the pairs as a
    :class:`~rlhf.models.PairBatch` (which also gives the one clear error for data that is not a dataset)."""
    if statistics and supports_statistics(score) and isinstance(dataset, PreferenceData):
        return pair_statistics(score, dataset, mdp, device)
    return PairBatch.from_dataset(dataset, mdp, device, score.uses_features)
