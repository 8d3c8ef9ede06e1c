"""Trajectory segments and their sampler (thesis §2, SPEC §1).

A segment σ = (s0, a0, s1, …, s_L) has ``L + 1`` states and ``L`` actions. Once it enters a terminal
state it stays there (the absorbing state): the MDP arrays give terminal states a self-loop with zero
features, so a transition *from* a terminal state has zero features, reward and advantage. Such a
transition is an "absorbing-state transition" (thesis §7.3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from rlhf.arrays import Transition, as_transition, check_terminal_mask, readonly
from rlhf.io import check_int_range

DEFAULT_SEGMENT_LENGTH = 3
_INT64_MAX = int(np.iinfo(np.int64).max)


@dataclass(frozen=True)
class Segments:
    """A batch of ``N`` segments of length ``L``; arrays are read-only."""

    states: NDArray[np.int64]
    """``(N, L + 1)``: s0 … s_L (for stochastic MDPs, the sampled next states)."""
    actions: NDArray[np.int64]
    """``(N, L)``: a0 … a_{L-1}."""

    def __post_init__(self) -> None:
        states = np.asarray(self.states)
        actions = np.asarray(self.actions)
        if states.ndim != 2 or actions.ndim != 2:
            raise ValueError(
                f"Segments: expected states (N, L+1) and actions (N, L), got {states.shape} and {actions.shape}"
            )
        if states.shape[0] != actions.shape[0] or states.shape[1] != actions.shape[1] + 1:
            raise ValueError(
                f"Segments: states {states.shape} and actions {actions.shape} do not match (N, L+1) and (N, L)"
            )
        if actions.shape[1] < 1:
            raise ValueError("Segments: segments need at least one action (L >= 1)")
        for name, arr in (("states", states), ("actions", actions)):
            if arr.size and not np.issubdtype(arr.dtype, np.integer):
                raise ValueError(f"Segments: {name} must be integers, got dtype {arr.dtype}")
        # Range-checked in their own dtype before the int64 cast (a uint64 >= 2**63 would wrap).
        states = check_int_range(states, "Segments: states", 0, _INT64_MAX) if states.size else states
        actions = check_int_range(actions, "Segments: actions", 0, _INT64_MAX) if actions.size else actions
        object.__setattr__(self, "states", readonly(states, np.int64))
        object.__setattr__(self, "actions", readonly(actions, np.int64))

    def __len__(self) -> int:
        return int(self.states.shape[0])

    @property
    def length(self) -> int:
        """L, the number of transitions."""
        return int(self.actions.shape[1])

    @property
    def start_states(self) -> NDArray[np.int64]:
        return self.states[:, 0]

    @property
    def end_states(self) -> NDArray[np.int64]:
        return self.states[:, -1]

    def __getitem__(self, index: slice | NDArray[np.integer] | list[int]) -> Segments:
        return Segments(self.states[index], self.actions[index])

    @staticmethod
    def concatenate(parts: list[Segments]) -> Segments:
        return Segments(np.concatenate([p.states for p in parts]), np.concatenate([p.actions for p in parts]))

    def check_mdp(self, n_states: int, n_actions: int) -> None:
        """Raise ``ValueError`` if a state or action index is out of range for the MDP."""
        if len(self) and self.states.max() >= n_states:
            raise ValueError(f"Segments: state index {self.states.max()} out of range for {n_states} states")
        if len(self) and self.actions.max() >= n_actions:
            raise ValueError(
                f"Segments: action index {self.actions.max()} out of range for {n_actions} actions"
            )

    # ------------------------------------------------------------------ derived
    def absorbing_mask(self, terminal_mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
        """``(N, L)``: transition t starts in a terminal (absorbing) state."""
        return np.asarray(terminal_mask, dtype=bool)[self.states[:, :-1]]

    def has_absorbing(self, terminal_mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
        """``(N,)``: the segment contains at least one absorbing-state transition."""
        return np.asarray(self.absorbing_mask(terminal_mask).any(axis=1))

    def feature_sums(self, feature_matrix: NDArray[np.float64]) -> NDArray[np.float64]:
        """``(N, K)``: Φ(σ) = Σ_t φ(s_t, a_t, s_{t+1}) (undiscounted, Eq. 2)."""
        fm = np.asarray(feature_matrix)
        out: NDArray[np.float64] = fm[self.states[:, :-1], self.actions, self.states[:, 1:]].sum(axis=1)
        return out

    def returns(self, reward: NDArray[np.float64]) -> NDArray[np.float64]:
        """``(N,)``: Σ_t g(s_t, a_t) for an ``(S, A)`` table ``g`` (a reward or an advantage).

        Every transition's entry is read, those from absorbing (terminal) states included: they count 0
        only if ``g`` is 0 on terminal states, as the tables of :mod:`rlhf.planning` and the MDP's
        ``reward_matrix`` are.
        """
        g = np.asarray(reward)
        vals = g[self.states[:, :-1], self.actions]
        out: NDArray[np.float64] = vals.sum(axis=1)
        return out

    def transition_returns(self, reward: NDArray[np.float64]) -> NDArray[np.float64]:
        """``(N,)``: Σ_t r(s_t, a_t, s_{t+1}) for an ``(S, A, S)`` reward tensor (realised transitions)."""
        r = np.asarray(reward)
        out: NDArray[np.float64] = r[self.states[:, :-1], self.actions, self.states[:, 1:]].sum(axis=1)
        return out


class _NextStateSampler:
    """Draws ``s' ~ P(· | s, a)`` for arrays of ``(s, a)`` from the rows of a CSR ``(S·A, S)`` matrix.

    Only the non-zero entries of each row are touched (``O(m · max row nnz)`` per call instead of the
    ``O(m · S)`` of densifying the rows). The draw is the inverse CDF of the row with a uniform
    ``u ∈ [0, 1)`` scaled by the row sum, with the row's entries summed in column order, so it picks the
    same successor as the inverse CDF of the dense row.
    """

    def __init__(self, transition: Transition, s_count: int, a_count: int) -> None:
        csr = sp.csr_matrix(transition if sp.issparse(transition) else np.reshape(transition, (-1, s_count)))
        csr.eliminate_zeros()
        if not csr.has_sorted_indices:
            csr = csr.sorted_indices()
        self.a_count = a_count
        self.indptr = csr.indptr.astype(np.int64)
        self.indices = csr.indices.astype(np.int64)
        self.data = csr.data.astype(np.float64)
        self.width = int(np.diff(self.indptr).max()) if csr.shape[0] else 0

    def __call__(
        self, s: NDArray[np.int64], a: NDArray[np.int64], u: NDArray[np.float64]
    ) -> NDArray[np.int64]:
        rows = s * self.a_count + a
        start = self.indptr[rows]
        count = self.indptr[rows + 1] - start
        if self.width == 1:
            first: NDArray[np.int64] = self.indices[start]
            return first
        k = np.arange(self.width)
        inside = k[None, :] < count[:, None]
        pos = np.where(inside, start[:, None] + k[None, :], 0)
        cum = np.cumsum(np.where(inside, self.data[pos], 0.0), axis=1)
        target = u[:, None] * cum[:, -1:]
        pick = np.minimum(((cum <= target) & inside).sum(axis=1), count - 1)
        picked: NDArray[np.int64] = self.indices[start + pick]
        return picked


def _check_start_states(start_states: NDArray[np.int64], n: int, s_count: int) -> NDArray[np.int64]:
    fixed = np.asarray(start_states)
    if fixed.shape != (n,):
        raise ValueError(f"start_states: expected shape ({n},), got {fixed.shape}")
    if n and not np.issubdtype(fixed.dtype, np.integer):
        raise ValueError(f"start_states: expected integer state indices, got dtype {fixed.dtype}")
    fixed = fixed.astype(np.int64)
    if n and (fixed.min() < 0 or fixed.max() >= s_count):
        bad = fixed[(fixed < 0) | (fixed >= s_count)][0]
        raise ValueError(f"start_states: state {bad} is outside 0..{s_count - 1}")
    return fixed


def _start_support(start_dist: NDArray[np.float64] | None, s_count: int) -> NDArray[np.int64]:
    """The states with positive start probability (all states for ``None``)."""
    if start_dist is None:
        return np.arange(s_count)
    d0 = np.asarray(start_dist, dtype=np.float64)
    if d0.shape != (s_count,):
        raise ValueError(f"start_dist: expected shape ({s_count},), got {d0.shape}")
    support = np.flatnonzero(d0 > 0)
    if support.size == 0:
        raise ValueError("start_dist: no state has positive probability")
    return support


def sample_segments(
    transition_matrix: Transition,
    n: int,
    rng: np.random.Generator,
    *,
    length: int = DEFAULT_SEGMENT_LENGTH,
    start_dist: NDArray[np.float64] | None = None,
    start_states: NDArray[np.int64] | None = None,
    terminal_mask: NDArray[np.bool_] | None = None,
    exclude_absorbing: bool = False,
    max_tries: int = 1000,
) -> Segments:
    """Sample ``n`` segments: start states from ``start_dist`` (uniform over its support), uniformly
    random actions, next states from ``P`` (vectorised over segments).

    Args:
        transition_matrix: ``(S, A, S)`` dense or ``(S·A, S)`` sparse.
        n: number of segments.
        rng: the only source of randomness.
        length: L, transitions per segment.
        start_dist: ``(S,)``; states with positive mass are drawn **uniformly** (default: all states).
        start_states: ``(n,)`` fixed start states instead (e.g. for same-start pairs).
        terminal_mask: ``(S,)``, needed for ``exclude_absorbing``.
        exclude_absorbing: resample segments containing transitions from the absorbing state
            (REFERENCE A6's option; a segment that *enters* a terminal at its last step is kept).
        max_tries: cap on resampling rounds.
    """
    p, s_count, a_count = as_transition(transition_matrix)
    if n < 0 or length < 1:
        raise ValueError(f"sample_segments: expected n >= 0 and length >= 1, got n={n}, length={length}")
    if max_tries < 1:
        raise ValueError(f"sample_segments: max_tries must be at least 1, got {max_tries}")
    if exclude_absorbing and terminal_mask is None:
        raise ValueError("sample_segments: exclude_absorbing needs terminal_mask")
    term = check_terminal_mask(terminal_mask, s_count)
    if start_states is not None:
        fixed = _check_start_states(start_states, n, s_count)

        def draw_starts(todo: NDArray[np.int64]) -> NDArray[np.int64]:
            return fixed[todo]

    else:
        support = _start_support(start_dist, s_count)

        def draw_starts(todo: NDArray[np.int64]) -> NDArray[np.int64]:
            return rng.choice(support, size=todo.size)

    step = _NextStateSampler(p, s_count, a_count)
    states = np.zeros((n, length + 1), dtype=np.int64)
    actions = np.zeros((n, length), dtype=np.int64)
    todo = np.arange(n)
    for _ in range(max_tries):
        if todo.size == 0:
            break
        s = draw_starts(todo)
        states[todo, 0] = s
        acts = rng.integers(0, a_count, size=(todo.size, length))
        actions[todo] = acts
        for t in range(length):
            s = step(s, acts[:, t], rng.random(todo.size))
            states[todo, t + 1] = s
        # Without exclude_absorbing every segment is kept; else redraw those with absorbing transitions.
        todo = todo[term[states[todo, :-1]].any(axis=1)] if exclude_absorbing else todo[:0]
    if todo.size:
        raise ValueError(
            f"sample_segments: could not avoid absorbing transitions in {max_tries} tries "
            f"({todo.size} of {n} segments still contain one)"
        )
    return Segments(states, actions)


def sample_pairs(
    transition_matrix: Transition,
    n: int,
    rng: np.random.Generator,
    *,
    length: int = DEFAULT_SEGMENT_LENGTH,
    start_dist: NDArray[np.float64] | None = None,
    terminal_mask: NDArray[np.bool_] | None = None,
    exclude_absorbing: bool = False,
    same_start: bool = False,
) -> tuple[Segments, Segments]:
    """Sample ``n`` pairs of independent segments; ``same_start`` makes both start in the same state."""
    first = sample_segments(
        transition_matrix,
        n,
        rng,
        length=length,
        start_dist=start_dist,
        terminal_mask=terminal_mask,
        exclude_absorbing=exclude_absorbing,
    )
    second = sample_segments(
        transition_matrix,
        n,
        rng,
        length=length,
        start_dist=start_dist,
        start_states=first.start_states if same_start else None,
        terminal_mask=terminal_mask,
        exclude_absorbing=exclude_absorbing,
    )
    return first, second
