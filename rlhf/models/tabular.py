"""Score models of a tabular MDP: a free ``(S, A)`` table and a linear function of the MDP's features."""

from __future__ import annotations

import hashlib
import warnings
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
import torch
from numpy.typing import ArrayLike
from torch import nn

from rlhf.models.base import TransitionScore
from rlhf.models.batch import PairBatch, SegmentBatch, signed_pair_index

__all__ = ["LinearScore", "SegmentIndex", "TabularScore", "segment_index"]


def _initial(init: ArrayLike | torch.Tensor | None, shape: tuple[int, ...], name: str) -> torch.Tensor:
    if init is None:
        return torch.zeros(shape, dtype=torch.float64)
    t = torch.as_tensor(np.array(init) if not isinstance(init, torch.Tensor) else init)
    t = t.to(torch.float64).clone()
    if tuple(t.shape) != shape:
        raise ValueError(f"{name}: initial values must have shape {shape}, got {tuple(t.shape)}")
    return t


class TabularScore(TransitionScore):
    """A free ``(S, A)`` table ``g(s, a)``; rows of absorbing (terminal) states are 0 and not parameters.

    Transitions *into* terminal states are ordinary parameters (the reference never trained those,
    REFERENCE pitfall 3).

    Args:
        n_states: ``S``.
        n_actions: ``A``.
        terminal_mask: ``(S,)`` absorbing states (default: none).
        init: ``(S, A)`` initial table (default: zeros).
    """

    table: nn.Parameter
    mask: torch.Tensor
    """``(S, A)`` float64: 1 where the table is a parameter, 0 on absorbing states."""

    def __init__(
        self,
        n_states: int,
        n_actions: int,
        terminal_mask: ArrayLike | None = None,
        init: ArrayLike | torch.Tensor | None = None,
    ) -> None:
        super().__init__()
        term = (
            np.zeros(n_states, dtype=bool) if terminal_mask is None else np.asarray(terminal_mask, dtype=bool)
        )
        if term.shape != (n_states,):
            raise ValueError(f"TabularScore: terminal_mask must have shape ({n_states},), got {term.shape}")
        mask = torch.as_tensor(~term, dtype=torch.float64)[:, None].expand(n_states, n_actions)
        self.register_buffer("mask", mask.clone())
        self.table = nn.Parameter(_initial(init, (n_states, n_actions), "TabularScore") * self.mask)

    @property
    def n_states(self) -> int:
        return int(self.table.shape[0])

    @property
    def n_actions(self) -> int:
        return int(self.table.shape[1])

    def flat_score_table(self) -> torch.Tensor:
        return (self.table * self.mask).reshape(-1)

    def transition_scores(self, batch: SegmentBatch) -> torch.Tensor:
        return self.flat_score_table()[batch.observations * self.n_actions + batch.actions]

    def score_difference(self, pairs: PairBatch) -> torch.Tensor:
        idx, sign = signed_pair_index(pairs, self.n_actions)
        return (self.flat_score_table()[idx] * sign).sum(dim=1)


@dataclass(frozen=True, eq=False)
class SegmentIndex:
    """The pairs of a :class:`PairBatch` as indices into their distinct segments (for a flat table).

    A segment's tabular score ``Σ_t g[s_t·A + a_t]`` depends only on the multiset of its trainable
    ``(s, a)`` entries (transitions from absorbing states contribute 0), so the ``N`` pairs are
    stored as ``first[i]``, ``second[i]`` into ``U`` distinct multisets ``entries (U, L)`` (padded
    with the sentinel ``S·A``, which reads a 0). Then ``d = u[first] − u[second]`` with
    ``u = Σ_t ĝ[entries[:, t]]`` and ``ĝ = [g, 0]``; ``U ≤ 2N`` and, on small MDPs, ``U ≪ N``.
    """

    entries: torch.Tensor
    """``(U, L)`` int64 flat ``s·A + a`` indices of each distinct segment's trainable entries,
    sorted, padded with ``n_entries``."""
    first: torch.Tensor
    """``(N,)`` int64: the distinct segment of each pair's first segment."""
    second: torch.Tensor
    """``(N,)`` int64: the distinct segment of each pair's second segment."""
    n_entries: int
    """``S·A`` (the sentinel index)."""
    _m: tuple[torch.Tensor, torch.Tensor] | None = field(default=None, init=False, repr=False)

    @property
    def n_segments(self) -> int:
        return int(self.entries.shape[0])

    def matrices(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``M (U, S·A)`` (``u = M g``: each distinct segment's visit counts) and ``Mᵀ``, sparse CSR,
        built once."""
        if self._m is None:
            width = int(self.entries.shape[1])
            rows = torch.arange(self.n_segments, device=self.entries.device).repeat_interleave(width)
            cols = self.entries.reshape(-1)
            keep = cols < self.n_entries
            values = torch.ones(int(keep.sum()), dtype=torch.float64, device=self.entries.device)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # "sparse CSR support is in beta"
                coo = torch.sparse_coo_tensor(
                    torch.stack([rows[keep], cols[keep]]), values, (self.n_segments, self.n_entries)
                )
                object.__setattr__(
                    self, "_m", (coo.coalesce().to_sparse_csr(), coo.t().coalesce().to_sparse_csr())
                )
        assert self._m is not None
        return self._m

    def segment_scores(self, flat_table: torch.Tensor) -> torch.Tensor:
        """``(U,)``: ``Σ_t flat_table[entries[:, t]]`` (the sentinel reads 0)."""
        return torch.mv(self.matrices()[0], flat_table)

    def scatter_segments(self, g_segment: torch.Tensor) -> torch.Tensor:
        """``(S·A,)``: the transpose of :meth:`segment_scores` applied to ``g_segment (U,)``."""
        return torch.mv(self.matrices()[1], g_segment)


def segment_index(pairs: PairBatch, n_actions: int, trainable: torch.Tensor) -> SegmentIndex:
    """The :class:`SegmentIndex` of ``pairs`` for a flat table of ``n_actions`` columns whose entries
    are trainable where ``trainable (S·A,)`` is nonzero (memoised on ``pairs``)."""
    n_entries = int(trainable.shape[0])
    idx, _ = signed_pair_index(pairs, n_actions)
    n, width = int(idx.shape[0]), int(idx.shape[1]) // 2

    def compute() -> torch.Tensor:
        flat = idx.cpu().numpy()
        flat = np.where(trainable.cpu().numpy()[flat] != 0, flat, n_entries)
        segments = np.sort(np.concatenate([flat[:, :width], flat[:, width:]]), axis=1)
        if (n_entries + 1) ** width < 2**62:
            key = np.zeros(2 * n, dtype=np.int64)
            for t in range(width):
                key = key * (n_entries + 1) + segments[:, t]
            _, first_at, inverse = np.unique(key, return_index=True, return_inverse=True)
            distinct = segments[first_at]
        else:
            distinct, inverse = np.unique(segments, axis=0, return_inverse=True)
        inv = torch.as_tensor(np.asarray(inverse, dtype=np.int64).reshape(-1), device=idx.device)
        return torch.cat([torch.as_tensor(distinct, dtype=torch.int64, device=idx.device).reshape(-1), inv])

    mask_key = hashlib.sha1(np.ascontiguousarray(trainable.cpu().numpy() != 0).tobytes()).hexdigest()[:16]
    packed = pairs.cached(f"segment_index{n_actions}:{mask_key}", compute)
    n_distinct = (int(packed.shape[0]) - 2 * n) // width
    entries = packed[: n_distinct * width].reshape(n_distinct, width)
    inverse = packed[n_distinct * width :]
    return SegmentIndex(entries, inverse[:n], inverse[n:], n_entries)


def feature_sums(batch: SegmentBatch) -> torch.Tensor:
    """``(N, K)``: realised ``Φ(σ) = Σ_t φ(s_t, a_t, s_{t+1})`` over the real transitions (Eq. 2).

    Raises:
        ValueError: the batch carries no features.
    """
    if batch.features is None:
        raise ValueError("LinearScore: the segment batch carries no transition features")
    return (batch.features * batch.mask[..., None]).sum(dim=1)


class LinearScore(TransitionScore):
    """``g(s, a, s') = φ(s, a, s')ᵀ w`` over K transition features (a linear reward, Eq. 2).

    Segment scores use the realised features ``Φ(σ) w``; the tabular reading uses the expected
    features ``φ̄(s, a) w`` when they are given.

    Args:
        n_features: ``K``.
        init: ``(K,)`` initial weights (default: zeros).
        expected_features: ``(S, A, K)`` ``E[φ(s, a, s')]`` of a tabular MDP (0 on absorbing states),
            for :meth:`score_table`.
    """

    uses_features: ClassVar[bool] = True
    weights: nn.Parameter
    expected_features: torch.Tensor | None
    """``(S·A, K)`` (row ``s·A + a``), not saved with the parameters."""

    def __init__(
        self,
        n_features: int,
        init: ArrayLike | torch.Tensor | None = None,
        expected_features: ArrayLike | None = None,
    ) -> None:
        super().__init__()
        self.weights = nn.Parameter(_initial(init, (n_features,), "LinearScore"))
        self._n_actions: int | None = None
        flat = None
        if expected_features is not None:
            phi = np.asarray(expected_features, dtype=np.float64)
            if phi.ndim != 3 or phi.shape[2] != n_features:
                raise ValueError(
                    f"LinearScore: expected_features must be (S, A, {n_features}), got {phi.shape}"
                )
            self._n_actions = int(phi.shape[1])
            flat = torch.tensor(phi.reshape(-1, n_features), dtype=torch.float64)
        self.register_buffer("expected_features", flat, persistent=False)

    @property
    def n_features(self) -> int:
        return int(self.weights.shape[0])

    @property
    def n_actions(self) -> int:
        if self._n_actions is None:
            raise NotImplementedError("LinearScore: no expected_features, so no (S, A) table")
        return self._n_actions

    def flat_score_table(self) -> torch.Tensor:
        if self.expected_features is None:
            raise NotImplementedError("LinearScore: built without expected_features, so no (S, A) table")
        return self.expected_features @ self.weights

    def transition_scores(self, batch: SegmentBatch) -> torch.Tensor:
        if batch.features is None:
            raise ValueError("LinearScore: the segment batch carries no transition features")
        return batch.features @ self.weights

    def segment_scores(self, batch: SegmentBatch) -> torch.Tensor:
        return feature_sums(batch) @ self.weights

    def score_difference(self, pairs: PairBatch) -> torch.Tensor:
        return feature_difference(pairs) @ self.weights


def feature_difference(pairs: PairBatch) -> torch.Tensor:
    """``(N, K)``: ``Φ(first) − Φ(second)`` (memoised on ``pairs``)."""
    return pairs.cached("feature_difference", lambda: feature_sums(pairs.first) - feature_sums(pairs.second))
