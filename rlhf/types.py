"""Structural types: what ``rlhf`` needs from an MDP (it never imports a concrete environment).

A tabular MDP is any object with the four read-only arrays of :class:`TabularMDP`. Four more members
are optional, each declared by its own one-member Protocol so that code asks for it by name
(``isinstance(mdp, SparseTransitions)``), never by probing attributes:

============================  ==========================================  =====================
Protocol                      member                                      used for
============================  ==========================================  =====================
:class:`SparseTransitions`    ``transition_sparse`` ``(S·A, S)`` CSR        10,000-state boards
:class:`ExpectedFeatures`     ``expected_features`` ``(S, A, K)``           skip the dense φ
:class:`TransitionFeatures`   ``features(s, a, s') -> (..., K)``            realised φ, no dense φ
:class:`RewardWeights`        ``reward_weights`` ``(K,)``                   the true reward
:class:`RewardMatrix`         ``reward_matrix`` ``(S, A)``                   the true reward, cheaply
============================  ==========================================  =====================

:func:`as_tabular_mdp` reads an MDP once, validates it and returns the frozen :class:`MDPArrays`
that the learners, labelers and planners work on. ``delivery_env.DeliveryMDP`` meets every Protocol
here; a tiny frozen dataclass of four arrays in a test meets :class:`TabularMDP`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from rlhf.arrays import Transition, as_transition, check_features, check_vector, readonly

__all__ = [
    "ExpectedFeatures",
    "MDPArrays",
    "PolicyTable",
    "RewardMDP",
    "RewardMatrix",
    "RewardWeights",
    "SparseTransitions",
    "TabularMDP",
    "TransitionFeatures",
    "as_tabular_mdp",
]


@runtime_checkable
class TabularMDP(Protocol):
    """Any object with these read-only arrays is a tabular MDP for ``rlhf``.

    Terminal states are absorbing: a self-loop with zero features. The optional members are declared
    by :class:`SparseTransitions`, :class:`ExpectedFeatures`, :class:`TransitionFeatures` and
    :class:`RewardWeights`.
    """

    @property
    def transition_matrix(self) -> NDArray[np.float64]:
        """``(S, A, S)``: ``P(s' | s, a)``."""
        ...

    @property
    def feature_matrix(self) -> NDArray[np.float64]:
        """``(S, A, S, K)``: φ(s, a, s')."""
        ...

    @property
    def terminal_mask(self) -> NDArray[np.bool_]:
        """``(S,)``: absorbing terminal states (self-loop, zero features)."""
        ...

    @property
    def initial_state_dist(self) -> NDArray[np.float64]:
        """``(S,)``: D0."""
        ...


@runtime_checkable
class SparseTransitions(Protocol):
    """Optional: the transition matrix as a sparse ``(S·A, S)`` matrix (row ``s·A + a``).

    When present it is used instead of ``transition_matrix``, which is then never built.
    """

    @property
    def transition_sparse(self) -> sp.csr_matrix: ...


@runtime_checkable
class ExpectedFeatures(Protocol):
    """Optional: ``(S, A, K)`` ``E[φ(s, a, s')]``, so the dense ``(S, A, S, K)`` tensor is not needed."""

    @property
    def expected_features(self) -> NDArray[np.float64]: ...


@runtime_checkable
class TransitionFeatures(Protocol):
    """Optional: φ(s, a, s') for arrays of transitions, so the dense tensor is not needed."""

    def features(
        self, state: NDArray[np.int64], action: NDArray[np.int64], next_state: NDArray[np.int64]
    ) -> NDArray[np.float64]:
        """``(..., K)`` for index arrays of one shape ``(...)``."""
        ...


@runtime_checkable
class RewardWeights(Protocol):
    """Optional: the true reward weights ``w (K,)``, ``r(s, a, s') = φ(s, a, s')ᵀ w``."""

    @property
    def reward_weights(self) -> NDArray[np.float64]: ...


@runtime_checkable
class RewardMatrix(Protocol):
    """Optional: the true expected reward ``(S, A)`` ``E[φ(s, a, s')ᵀ w]`` (cheaper than the features)."""

    @property
    def reward_matrix(self) -> NDArray[np.float64]: ...


@runtime_checkable
class RewardMDP(TabularMDP, RewardWeights, Protocol):
    """A :class:`TabularMDP` that also knows its true reward weights ``(K,)``."""


@runtime_checkable
class PolicyTable(Protocol):
    """A policy object that exposes its ``(S, A)`` action probabilities (e.g. ``rlhf.policies.TabularPolicy``)."""

    @property
    def probabilities(self) -> NDArray[np.float64]: ...


@dataclass(frozen=True, eq=False)
class MDPArrays:
    """The validated arrays of a tabular MDP, read once by :func:`as_tabular_mdp`; read-only.

    ``transition`` is the MDP's sparse matrix if it offers one (:class:`SparseTransitions`), else its
    dense ``transition_matrix``. ``MDPArrays`` is itself a :class:`TabularMDP` (``transition_matrix``
    and ``feature_matrix`` are built on first access), so it can be passed wherever an MDP is taken.
    """

    transition: Transition = field(repr=False)
    """``(S, A, S)`` dense or ``(S·A, S)`` CSR ``P(s' | s, a)``."""
    terminal_mask: NDArray[np.bool_] = field(repr=False)
    """``(S,)``: absorbing states."""
    initial_state_dist: NDArray[np.float64] = field(repr=False)
    """``(S,)``: D0."""
    expected_features: NDArray[np.float64] = field(repr=False)
    """``(S, A, K)``: ``E[φ(s, a, s')]``, zero on terminal (absorbing) states."""
    reward_weights: NDArray[np.float64] | None = field(default=None, repr=False)
    """``(K,)``: the true reward weights, if the MDP knows them."""
    source: TabularMDP | None = field(default=None, repr=False, compare=False)
    """The object read (for the realised features φ(s, a, s') and the dense ``feature_matrix``)."""

    def __post_init__(self) -> None:
        if not isinstance(self.transition, np.ndarray) and not sp.issparse(self.transition):
            raise TypeError("MDPArrays: transition must be an (S, A, S) array or a sparse (S*A, S) matrix")
        p, s_count, a_count = as_transition(self.transition)
        term = check_vector("terminal_mask", self.terminal_mask, s_count, dtype=bool)
        d0 = check_vector("initial_state_dist", self.initial_state_dist, s_count)
        ef = check_features(self.expected_features, s_count, a_count).copy()
        ef[term] = 0.0
        if isinstance(p, np.ndarray):
            p = readonly(p)
        object.__setattr__(self, "transition", p)
        object.__setattr__(self, "terminal_mask", readonly(term))
        object.__setattr__(self, "initial_state_dist", readonly(d0))
        object.__setattr__(self, "expected_features", readonly(ef))
        if self.reward_weights is not None:
            w = check_vector("reward_weights", self.reward_weights, ef.shape[2])
            if not np.all(np.isfinite(w)):
                raise ValueError("reward_weights: contains NaN or infinite values")
            object.__setattr__(self, "reward_weights", readonly(w))

    # ------------------------------------------------------------------ sizes
    @property
    def n_states(self) -> int:
        return int(self.terminal_mask.shape[0])

    @property
    def n_actions(self) -> int:
        return int(self.expected_features.shape[1])

    @property
    def n_features(self) -> int:
        return int(self.expected_features.shape[2])

    @property
    def is_sparse(self) -> bool:
        """Whether :attr:`transition` is a sparse ``(S·A, S)`` matrix."""
        return bool(sp.issparse(self.transition))

    # ------------------------------------------------------------------ TabularMDP
    @property
    def transition_matrix(self) -> NDArray[np.float64]:
        """``(S, A, S)`` dense (built from the sparse matrix if that is what the MDP offered)."""
        if isinstance(self.transition, np.ndarray):
            return self.transition
        dense = np.asarray(self.transition.toarray()).reshape(self.n_states, self.n_actions, self.n_states)
        return readonly(dense)

    @property
    def feature_matrix(self) -> NDArray[np.float64]:
        """``(S, A, S, K)``: φ(s, a, s') of the source MDP."""
        if self.source is None:
            raise ValueError("MDPArrays: no source MDP to read the (S, A, S, K) feature_matrix from")
        return np.asarray(self.source.feature_matrix, dtype=np.float64)

    # ------------------------------------------------------------------ derived
    @property
    def reward_matrix(self) -> NDArray[np.float64]:
        """``(S, A)``: the true expected reward ``φ̄ w`` (needs :attr:`reward_weights`)."""
        if self.reward_weights is None:
            raise ValueError("reward_matrix: the MDP has no reward_weights")
        return readonly(self.expected_features @ self.reward_weights)

    def transition_features(
        self, state: NDArray[np.int64], action: NDArray[np.int64], next_state: NDArray[np.int64]
    ) -> NDArray[np.float64]:
        """``(..., K)``: realised φ(s, a, s'), zero for transitions from absorbing states."""
        s = np.asarray(state)
        if isinstance(self.source, TransitionFeatures):
            phi = np.asarray(self.source.features(s, np.asarray(action), np.asarray(next_state)), np.float64)
        else:
            phi = self.feature_matrix[s, action, next_state]
        return np.where(self.terminal_mask[s][..., None], 0.0, phi)


def as_tabular_mdp(mdp: TabularMDP | MDPArrays) -> MDPArrays:
    """Read and validate any :class:`TabularMDP` into :class:`MDPArrays` (returned as is if it already is one).

    Uses the optional members where the MDP declares them: ``transition_sparse`` instead of the dense
    ``transition_matrix``, ``expected_features`` instead of ``Σ_s' P φ``, ``reward_weights``.

    Raises:
        TypeError: if ``mdp`` lacks a member of :class:`TabularMDP`.
        ValueError: on arrays of the wrong shape, or invalid probabilities.
    """
    if isinstance(mdp, MDPArrays):
        return mdp
    try:
        transition: Any = (
            mdp.transition_sparse if isinstance(mdp, SparseTransitions) else mdp.transition_matrix
        )
        terminal = mdp.terminal_mask
        d0 = mdp.initial_state_dist
        if isinstance(mdp, ExpectedFeatures):
            expected = np.asarray(mdp.expected_features, dtype=np.float64)
        else:
            p, s_count, a_count = as_transition(transition)
            dense = p if isinstance(p, np.ndarray) else p.toarray().reshape(s_count, a_count, s_count)
            expected = np.einsum("sat,satk->sak", dense, np.asarray(mdp.feature_matrix, dtype=np.float64))
    except AttributeError as e:
        raise TypeError(
            f"mdp: expected a TabularMDP (transition_matrix, feature_matrix, terminal_mask, "
            f"initial_state_dist), got {type(mdp).__name__} ({e})"
        ) from None
    weights = mdp.reward_weights if isinstance(mdp, RewardWeights) else None
    return MDPArrays(transition, terminal, d0, expected, weights, source=mdp)
