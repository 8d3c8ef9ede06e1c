"""Validated arrays: the checks every public function of ``rlhf`` runs on what it is given.

Each check returns a new array (never a view of the caller's) or raises ``ValueError`` naming the
argument, the expected shape or range and what it got. :func:`readonly` is the one way ``rlhf``
freezes an array it stores.

Transition matrices are dense ``(S, A, S)`` arrays or ``scipy.sparse`` matrices of shape ``(S·A, S)``
(row ``s·A + a``); :data:`Transition` is either.
"""

from __future__ import annotations

from typing import Any, Union

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, DTypeLike, NDArray

__all__ = [
    "DENSE_LIMIT",
    "Transition",
    "as_transition",
    "check_features",
    "check_gamma",
    "check_policies",
    "check_policy",
    "check_reward",
    "check_terminal_mask",
    "check_vector",
    "compact_transition",
    "readonly",
]

Transition = Union[NDArray[np.float64], sp.spmatrix, sp.sparray]
"""A transition matrix: dense ``(S, A, S)`` or sparse ``(S·A, S)`` (validated ones are CSR)."""

DENSE_LIMIT = 1500
"""Dense arrays and dense linear solves up to this many states; sparse ones above."""


def readonly(a: ArrayLike, dtype: DTypeLike | None = None) -> NDArray[Any]:
    """A read-only copy of ``a`` (optionally converted to ``dtype``)."""
    out: NDArray[Any] = np.array(a, dtype=dtype, copy=True)
    out.flags.writeable = False
    return out


def as_transition(transition: Any, n_actions: int | None = None) -> tuple[Transition, int, int]:
    """Validate a transition matrix; return it (dense float64 or CSR) with ``(S, A)``.

    Args:
        transition: ``(S, A, S)`` array or a ``scipy.sparse`` ``(S·A, S)`` matrix.
        n_actions: ``A`` for a sparse matrix (default: rows / columns).

    Raises:
        ValueError: on a bad shape, negative or non-finite entries, or rows that do not sum to 1.
    """
    if sp.issparse(transition):
        rows, s_count = transition.shape
        if n_actions is None:
            if rows % s_count:
                raise ValueError(
                    f"transition_matrix: sparse shape {transition.shape} is not (S*A, S) for an integer A"
                )
            n_actions = rows // s_count
        if rows != s_count * n_actions:
            raise ValueError(
                f"transition_matrix: sparse shape {transition.shape}, expected ({s_count}*{n_actions}, {s_count})"
            )
        csr = sp.csr_matrix(transition)
        if csr.nnz and (csr.data.min() < 0 or not np.all(np.isfinite(csr.data))):
            raise ValueError("transition_matrix: probabilities must be finite and non-negative")
        sums = np.asarray(csr.sum(axis=1)).ravel()
        bad = np.flatnonzero(np.abs(sums - 1.0) > 1e-8)
        if bad.size:
            s, a = divmod(int(bad[0]), n_actions)
            raise ValueError(
                f"transition_matrix: probabilities of (state {s}, action {a}) sum to {sums[bad[0]]:.6g}, expected 1"
            )
        return csr, int(s_count), int(n_actions)
    p = np.asarray(transition, dtype=np.float64)
    if p.ndim != 3 or p.shape[0] != p.shape[2]:
        raise ValueError(f"transition_matrix: expected shape (S, A, S), got {p.shape}")
    if not np.all(np.isfinite(p)) or (p < 0).any():
        raise ValueError("transition_matrix: probabilities must be finite and non-negative")
    sums = p.sum(axis=2)
    bad_sa = np.argwhere(np.abs(sums - 1.0) > 1e-8)
    if bad_sa.size:
        s, a = bad_sa[0]
        raise ValueError(
            f"transition_matrix: probabilities of (state {s}, action {a}) sum to {sums[s, a]:.6g}, expected 1"
        )
    return p, int(p.shape[0]), int(p.shape[1])


def compact_transition(transition: Transition, n_states: int, n_actions: int) -> Transition:
    """A validated transition matrix, sparse ones made dense ``(S, A, S)`` up to :data:`DENSE_LIMIT` states.

    Dense products are the fastest for small MDPs; sparse ones keep 10,000-state boards in memory.
    """
    if sp.issparse(transition) and n_states <= DENSE_LIMIT:
        dense = np.asarray(sp.csr_matrix(transition).toarray()).reshape(n_states, n_actions, n_states)
        dense.flags.writeable = False  # read-only: the solver cache needs no checksum for it
        return dense
    return transition


def check_vector(name: str, v: ArrayLike, n: int, dtype: DTypeLike = np.float64) -> NDArray[Any]:
    """``v`` as an ``(n,)`` array of ``dtype``."""
    arr: NDArray[Any] = np.asarray(v, dtype=dtype)
    if arr.shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},), got {arr.shape}")
    return arr


def check_terminal_mask(terminal_mask: ArrayLike | None, n_states: int) -> NDArray[np.bool_]:
    """``(S,)`` bool terminal mask (all False for ``None``)."""
    if terminal_mask is None:
        return np.zeros(n_states, dtype=bool)
    return check_vector("terminal_mask", terminal_mask, n_states, dtype=bool)


def check_reward(reward_matrix: ArrayLike, n_states: int, n_actions: int) -> NDArray[np.float64]:
    """A finite ``(S, A)`` reward table."""
    r = np.asarray(reward_matrix, dtype=np.float64)
    if r.shape != (n_states, n_actions):
        raise ValueError(f"reward_matrix: expected shape ({n_states}, {n_actions}), got {r.shape}")
    if not np.all(np.isfinite(r)):
        raise ValueError("reward_matrix: contains NaN or infinite values")
    return r


def check_policy(policy: ArrayLike, n_states: int, n_actions: int) -> NDArray[np.float64]:
    """An ``(S, A)`` table of action probabilities (rows sum to 1)."""
    pi = np.asarray(policy, dtype=np.float64)
    if pi.shape != (n_states, n_actions):
        raise ValueError(
            f"policy: expected shape ({n_states}, {n_actions}) of action probabilities, got {pi.shape}"
        )
    if (pi < 0).any() or not np.all(np.isfinite(pi)):
        raise ValueError("policy: probabilities must be finite and non-negative")
    sums = pi.sum(axis=1)
    bad = np.flatnonzero(np.abs(sums - 1.0) > 1e-8)
    if bad.size:
        raise ValueError(f"policy: probabilities of state {bad[0]} sum to {sums[bad[0]]:.6g}, expected 1")
    return pi


def check_policies(policy: ArrayLike, n_states: int, n_actions: int) -> tuple[NDArray[np.float64], bool]:
    """``(P, S, A)`` policies and whether a single ``(S, A)`` policy was given."""
    pi = np.asarray(policy, dtype=np.float64)
    single = pi.ndim == 2
    if single:
        pi = pi[None]
    if pi.ndim != 3 or pi.shape[1:] != (n_states, n_actions):
        raise ValueError(
            f"policy: expected shape ({n_states}, {n_actions}) or (P, {n_states}, {n_actions}), got {np.shape(policy)}"
        )
    if (pi < 0).any() or not np.all(np.isfinite(pi)):
        raise ValueError("policy: probabilities must be finite and non-negative")
    sums = pi.sum(axis=2)
    bad = np.argwhere(np.abs(sums - 1.0) > 1e-8)
    if bad.size:
        p_i, s = bad[0]
        raise ValueError(
            f"policy: probabilities of policy {p_i}, state {s} sum to {sums[p_i, s]:.6g}, expected 1"
        )
    return pi, single


def check_features(expected_features: ArrayLike, n_states: int, n_actions: int) -> NDArray[np.float64]:
    """A finite ``(S, A, K)`` expected-feature array."""
    phi = np.asarray(expected_features, dtype=np.float64)
    if phi.ndim != 3 or phi.shape[:2] != (n_states, n_actions):
        raise ValueError(f"expected_features: expected shape ({n_states}, {n_actions}, K), got {phi.shape}")
    if not np.all(np.isfinite(phi)):
        raise ValueError("expected_features: contains NaN or infinite values")
    return phi


def check_gamma(gamma: float) -> float:
    """A discount in ``[0, 1]``."""
    if not (0.0 <= gamma <= 1.0):
        raise ValueError(f"gamma: expected a discount in [0, 1], got {gamma}")
    return float(gamma)
