"""Score models of a tabular MDP: a free ``(S, A)`` table and a linear function of the MDP's features."""

from __future__ import annotations

from typing import ClassVar

import numpy as np
import torch
from numpy.typing import ArrayLike
from torch import nn

from rlhf.models.base import TransitionScore
from rlhf.models.batch import PairBatch, SegmentBatch, signed_pair_index

__all__ = ["LinearScore", "TabularScore"]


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
