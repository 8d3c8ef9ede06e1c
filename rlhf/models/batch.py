"""The tensors a score model reads: a batch of segments and a batch of labelled pairs.

A segment of L transitions is stored transition by transition, so the same batch type carries tabular
segments (state indices), segments of any Gymnasium env (observation vectors) and, where the env or
MDP provides them, the realised transition features φ(s, a, s'). Every model reads only what it
needs: a tabular model the indices, a linear model the features, an MLP the observations.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
import scipy.sparse as sp
import torch
from numpy.typing import NDArray

from rlhf.segments import Segments
from rlhf.types import MDPArrays

__all__ = [
    "PairBatch",
    "PreferenceData",
    "SegmentBatch",
    "check_preference_data",
    "follows_dynamics",
    "realised_features",
    "signed_pair_index",
]


@runtime_checkable
class PreferenceData(Protocol):
    """What a learner reads from a dataset (``rlhf.datasets.PreferenceDataset`` satisfies it)."""

    @property
    def first(self) -> Segments: ...

    @property
    def second(self) -> Segments: ...

    @property
    def labels(self) -> NDArray[np.float64]:
        """``(N,)``: ``P(first ≻ second)``."""
        ...


@dataclass(frozen=True, eq=False)
class SegmentBatch:
    """``N`` segments of ``L`` transitions ``(o_t, a_t, o_{t+1})``, as tensors on one device.

    A transition *from* the absorbing state (after the segment terminated) has ``mask = 0``: it
    contributes 0 to every score (SPEC §1), and its ``features`` are 0.
    """

    observations: torch.Tensor
    """``(N, L)`` int64 state indices (tabular MDPs), or ``(N, L, D)`` float observation vectors."""
    actions: torch.Tensor
    """``(N, L)`` int64 discrete actions."""
    next_observations: torch.Tensor
    """Same layout as :attr:`observations`: the state reached by each transition."""
    mask: torch.Tensor
    """``(N, L)`` float64: 1 for a real transition, 0 for one from the absorbing state."""
    features: torch.Tensor | None = None
    """``(N, L, K)`` float64 realised φ(s, a, s'), 0 where ``mask`` is 0; None if not available."""

    def __post_init__(self) -> None:
        n_l = tuple(self.actions.shape)
        if self.actions.ndim != 2 or self.actions.dtype != torch.int64:
            raise ValueError(
                f"SegmentBatch: actions must be an (N, L) int64 tensor, got {self.actions.dtype} {n_l}"
            )
        if tuple(self.observations.shape[:2]) != n_l or self.observations.ndim not in (2, 3):
            raise ValueError(
                f"SegmentBatch: observations must be (N, L) or (N, L, D) with (N, L) = {n_l}, got "
                f"{tuple(self.observations.shape)}"
            )
        if self.next_observations.shape != self.observations.shape:
            raise ValueError(
                f"SegmentBatch: next_observations {tuple(self.next_observations.shape)} must match "
                f"observations {tuple(self.observations.shape)}"
            )
        if tuple(self.mask.shape) != n_l:
            raise ValueError(f"SegmentBatch: mask must have shape {n_l}, got {tuple(self.mask.shape)}")
        if self.features is not None and (self.features.ndim != 3 or tuple(self.features.shape[:2]) != n_l):
            raise ValueError(
                f"SegmentBatch: features must have shape ({n_l[0]}, {n_l[1]}, K), got {tuple(self.features.shape)}"
            )

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    @property
    def length(self) -> int:
        """L, transitions per segment."""
        return int(self.actions.shape[1])

    def __getitem__(self, rows: torch.Tensor) -> SegmentBatch:
        """The segments ``rows`` (an index tensor)."""
        return SegmentBatch(
            self.observations[rows],
            self.actions[rows],
            self.next_observations[rows],
            self.mask[rows],
            None if self.features is None else self.features[rows],
        )

    @classmethod
    def from_segments(
        cls,
        segments: Segments,
        mdp: MDPArrays,
        device: torch.device | str = "cpu",
        with_features: bool = False,
    ) -> SegmentBatch:
        """Tabular segments of ``mdp``: state indices, the absorbing mask and optionally realised φ.

        Raises:
            ValueError: a state or action index out of range for the MDP.
        """
        segments.check_mdp(mdp.n_states, mdp.n_actions)
        s, a, s2 = segments.states[:, :-1], segments.actions, segments.states[:, 1:]
        mask = ~mdp.terminal_mask[s]
        features = None
        if with_features:
            features = torch.as_tensor(
                realised_features(mdp, s, a, s2, mask), dtype=torch.float64, device=device
            )
        return cls(
            torch.tensor(s, dtype=torch.int64, device=device),
            torch.tensor(a, dtype=torch.int64, device=device),
            torch.tensor(s2, dtype=torch.int64, device=device),
            torch.tensor(mask, dtype=torch.float64, device=device),
            features,
        )


def _successors(mdp: MDPArrays) -> NDArray[np.int64] | None:
    """``(S, A)`` the one next state of every (s, a) if the MDP is deterministic, else None."""
    p = mdp.transition
    if sp.issparse(p):
        csr = sp.csr_matrix(p)
        if csr.nnz != csr.shape[0] or not np.all(np.diff(csr.indptr) == 1) or not np.all(csr.data == 1.0):
            return None
        return np.asarray(csr.indices, dtype=np.int64).reshape(mdp.n_states, mdp.n_actions)
    dense = np.asarray(p)
    if not np.all(dense.max(axis=2) == 1.0):
        return None
    out: NDArray[np.int64] = dense.argmax(axis=2)
    return out


def realised_features(
    mdp: MDPArrays, s: NDArray[np.int64], a: NDArray[np.int64], s2: NDArray[np.int64], mask: NDArray[np.bool_]
) -> NDArray[np.float64]:
    """``(N, L, K)``: realised ``φ(s_t, a_t, s_{t+1})`` of segment transitions (0 from absorbing states,
    ``mask`` = not absorbing): a gather of ``φ̄`` on a deterministic MDP, else the MDP's own features."""
    phi = _deterministic_features(mdp, s, a, s2, mask)
    return mdp.transition_features(s, a, s2) if phi is None else phi


def follows_dynamics(
    mdp: MDPArrays, s: NDArray[np.int64], a: NDArray[np.int64], s2: NDArray[np.int64], mask: NDArray[np.bool_]
) -> bool:
    """Whether the MDP is deterministic and every transition ``(s, a, s2)`` where ``mask`` is true goes to
    its one successor — then the realised features ``φ(s, a, s')`` are the expected ``φ̄(s, a)``."""
    nxt = _successors(mdp)
    return nxt is not None and bool(np.all(nxt[s, a][mask] == s2[mask]))


def _deterministic_features(
    mdp: MDPArrays, s: NDArray[np.int64], a: NDArray[np.int64], s2: NDArray[np.int64], mask: NDArray[np.bool_]
) -> NDArray[np.float64] | None:
    """Realised ``φ(s, a, s')`` as the expected ``φ̄(s, a)`` (a gather) where that is exact: on a
    deterministic MDP whose segments follow its dynamics, ``φ̄(s, a) = φ(s, a, s')`` for the one ``s'``
    (and ``φ̄ = 0`` on absorbing states, as the realised features are). None otherwise."""
    if not follows_dynamics(mdp, s, a, s2, mask):
        return None
    phi: NDArray[np.float64] = mdp.expected_features[s, a]
    return phi


@dataclass(frozen=True, eq=False)
class PairBatch:
    """``N`` labelled pairs: ``labels[i] = P(first[i] ≻ second[i])``.

    Derived tensors a model computes from the batch (e.g. the signed ``(s, a)`` index of every pair)
    are memoised per batch with :meth:`cached`; the batch itself never changes.
    """

    first: SegmentBatch
    second: SegmentBatch
    labels: torch.Tensor
    """``(N,)`` float64 in ``[0, 1]``."""
    _memo: dict[str, torch.Tensor] = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self) -> None:
        n = len(self.first)
        if len(self.second) != n or tuple(self.labels.shape) != (n,):
            raise ValueError(
                f"PairBatch: first ({n}), second ({len(self.second)}) and labels {tuple(self.labels.shape)} "
                "must have the same length"
            )

    def __len__(self) -> int:
        return int(self.labels.shape[0])

    def __getitem__(self, rows: torch.Tensor) -> PairBatch:
        """The pairs ``rows`` (an index tensor)."""
        return PairBatch(self.first[rows], self.second[rows], self.labels[rows])

    def cached(self, key: str, compute: Callable[[], torch.Tensor]) -> torch.Tensor:
        """``compute()``, computed once per batch and key."""
        if key not in self._memo:
            self._memo[key] = compute()
        return self._memo[key]

    @classmethod
    def from_dataset(
        cls,
        dataset: PreferenceData,
        mdp: MDPArrays,
        device: torch.device | str = "cpu",
        with_features: bool = False,
    ) -> PairBatch:
        """Tabular pairs from a dataset of :class:`~rlhf.segments.Segments` on ``mdp``.

        Raises:
            TypeError: ``dataset`` lacks ``first``, ``second`` or ``labels``.
            ValueError: mismatched lengths, no pairs, labels outside ``[0, 1]``, indices out of range.
        """
        first, second, labels = check_preference_data(dataset)
        return cls(
            SegmentBatch.from_segments(first, mdp, device, with_features),
            SegmentBatch.from_segments(second, mdp, device, with_features),
            torch.tensor(np.array(labels), dtype=torch.float64, device=device),
        )


def check_preference_data(dataset: PreferenceData) -> tuple[Segments, Segments, NDArray[np.float64]]:
    """``(first, second, labels)`` of a dataset, checked: pairs of equal count, at least one, labels in ``[0, 1]``.

    Raises:
        TypeError: ``dataset`` lacks ``first``, ``second`` or ``labels``.
        ValueError: mismatched lengths, no pairs, labels outside ``[0, 1]``.
    """
    if not isinstance(dataset, PreferenceData):
        raise TypeError(
            "dataset: expected an object with first, second and labels (e.g. a PreferenceDataset)"
        )
    first, second = dataset.first, dataset.second
    labels = np.asarray(dataset.labels, dtype=np.float64)
    n = len(first)
    if len(second) != n or labels.shape != (n,):
        raise ValueError(
            f"dataset: first ({len(first)}), second ({len(second)}) and labels {labels.shape} must have "
            "the same length"
        )
    if n == 0:
        raise ValueError("dataset: no preference pairs")
    if not np.all(np.isfinite(labels)) or labels.min() < 0 or labels.max() > 1:
        raise ValueError("dataset: labels must be probabilities P(first ≻ second) in [0, 1]")
    return first, second, labels


def signed_pair_index(pairs: PairBatch, n_actions: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(idx (N, 2L), sign (2L,))``: the flat ``s·A + a`` index of every transition of both segments
    and its sign (+1 first, −1 second), so ``Σ_t g(σ1, t) − Σ_t g(σ2, t) = (g[idx] · sign).sum(1)``
    for a flat ``(S·A,)`` table ``g`` that is 0 on absorbing states (memoised on ``pairs``)."""

    def index() -> torch.Tensor:
        i1 = pairs.first.observations * n_actions + pairs.first.actions
        i2 = pairs.second.observations * n_actions + pairs.second.actions
        return torch.cat([i1, i2], dim=1)

    def sign() -> torch.Tensor:
        length = pairs.first.length
        ones = torch.ones(length, dtype=torch.float64, device=pairs.labels.device)
        return torch.cat([ones, -ones])

    return pairs.cached(f"idx{n_actions}", index), pairs.cached("sign", sign)
