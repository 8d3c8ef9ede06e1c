"""The pool of segment pairs a study shows, and the statistics each condition displays.

A pool is two :class:`rlhf.segments.Segments` batches of equal size and length on one board (the
delivery task, thesis Fig. 3). Pairs come from :func:`rlhf.segments.sample_pairs` (seeded) or from a
:class:`rlhf.datasets.PreferenceDataset` file. Every segment must be a real path on the board (each
transition possible under the board's dynamics) starting in a cell an episode can start in, so that
what participants see is what the exported dataset says they saw.
"""

from __future__ import annotations

import os
import sqlite3
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from delivery_env import Board, DeliveryMDP, compile_board, delivery_task
from rlhf.planning import value_iteration
from rlhf.segments import DEFAULT_SEGMENT_LENGTH, Segments, sample_pairs


@dataclass(frozen=True)
class SegmentStats:
    """Per-segment statistics under the true reward at γ = 1 (arrays ``(N,)``, read-only)."""

    partial_return: NDArray[np.float64]
    """Σ_t r(s_t, a_t, s_{t+1}) — the Σr condition's "SCORE" (Eq. 2)."""
    value_start: NDArray[np.float64]
    """V*(s_0) — "BEST POSSIBLE SCORE FROM START"."""
    value_end: NDArray[np.float64]
    """V*(s_L) (0 when s_L is terminal)."""

    @property
    def best_given_steps(self) -> NDArray[np.float64]:
        """Σr + V*(s_L) — "BEST POSSIBLE SCORE GIVEN THESE L STEPS"."""
        return self.partial_return + self.value_end

    @property
    def regret(self) -> NDArray[np.float64]:
        """V*(s_0) − (Σr + V*(s_L)) — "OPPORTUNITY COST", the deterministic regret (Eq. 3)."""
        return self.value_start - self.best_given_steps


def _ro(a: NDArray) -> NDArray:
    a = np.array(a, dtype=np.float64, copy=True)
    a.flags.writeable = False
    return a


def segment_stats(mdp: DeliveryMDP, segments: Segments, values: NDArray[np.float64]) -> SegmentStats:
    """Statistics of ``segments`` under ``mdp``'s reward.

    Args:
        mdp: the compiled board.
        segments: ``N`` segments, states ``(N, L+1)`` and actions ``(N, L)``.
        values: ``(S,)`` V* at γ = 1.
    """
    s, a, s2 = segments.states[:, :-1], segments.actions, segments.states[:, 1:]
    ret = mdp.features(s, a, s2).sum(axis=1) @ mdp.reward_weights
    return SegmentStats(_ro(ret), _ro(values[segments.start_states]), _ro(values[segments.end_states]))


def board_values(mdp: DeliveryMDP) -> NDArray[np.float64]:
    """``(S,)`` V* at γ = 1 under the board's true reward (read-only)."""
    vi = value_iteration(mdp.transition_sparse, mdp.reward_matrix, mdp.terminal_mask, gamma=1.0)
    if not vi.converged:
        raise ValueError(f"value iteration did not converge on board {mdp.board.name!r}")
    return _ro(vi.values)


class PairSource(Protocol):
    """Where the app finds the pair it shows: a fixed :class:`PairPool`, or the pairs an online loop
    posted (:class:`elicitation.queue.QueuePairs`)."""

    @property
    def board(self) -> Board: ...

    @property
    def length(self) -> int:
        """L, transitions per segment."""
        ...

    def pair(
        self, conn: sqlite3.Connection, pair_id: int
    ) -> tuple[Segments, Segments, SegmentStats, SegmentStats]:
        """Pair ``pair_id``'s two segments (one each) and their statistics."""
        ...


def check_segments_on_board(mdp: DeliveryMDP, segments: Segments, which: str) -> None:
    """Raise ``ValueError`` unless every segment is a possible path on ``mdp``'s board that starts in a
    start cell (not a house, goal or sheep)."""
    segments.check_mdp(mdp.n_states, mdp.n_actions)
    if len(segments) == 0:
        return
    start_ok = mdp.initial_state_dist[segments.start_states] > 0
    if not start_ok.all():
        i = int(np.flatnonzero(~start_ok)[0])
        r, c = mdp.board.cell(int(segments.start_states[i]))
        raise ValueError(
            f"{which} segment of pair {i} starts in cell (row {r}, col {c}), which is a house, goal or "
            "sheep; participants can only be shown segments that start where an episode can start"
        )
    probs = mdp.transition_sparse[
        (segments.states[:, :-1] * mdp.n_actions + segments.actions).ravel(), segments.states[:, 1:].ravel()
    ]
    possible = np.asarray(probs).reshape(segments.actions.shape) > 0
    if not possible.all():
        i, t = (int(v) for v in np.argwhere(~possible)[0])
        raise ValueError(
            f"{which} segment of pair {i}: step {t} (state {segments.states[i, t]}, action "
            f"{segments.actions[i, t]}) cannot reach state {segments.states[i, t + 1]} on this board"
        )


@dataclass(frozen=True, eq=False)
class PairPool:
    """The pairs a study may show: ``first[i]`` and ``second[i]`` form pair ``i`` (its pair id).

    Build one with :meth:`sample` or :meth:`from_dataset`; the statistics are computed on creation.
    """

    board: Board
    first: Segments
    second: Segments
    mdp: DeliveryMDP = field(init=False, repr=False)
    values: NDArray[np.float64] = field(init=False, repr=False)
    """``(S,)`` V* at γ = 1 under the true reward."""
    first_stats: SegmentStats = field(init=False, repr=False)
    second_stats: SegmentStats = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if len(self.first) != len(self.second) or self.first.length != self.second.length:
            raise ValueError(
                f"PairPool: first {self.first.states.shape} and second {self.second.states.shape} must hold "
                "the same number of segments of the same length"
            )
        if len(self.first) == 0:
            raise ValueError("PairPool: no pairs")
        mdp = compile_board(self.board)
        check_segments_on_board(mdp, self.first, "first")
        check_segments_on_board(mdp, self.second, "second")
        try:
            values = board_values(mdp)
        except ValueError as e:
            raise ValueError(f"PairPool: {e}") from None
        object.__setattr__(self, "mdp", mdp)
        object.__setattr__(self, "values", values)
        object.__setattr__(self, "first_stats", segment_stats(mdp, self.first, values))
        object.__setattr__(self, "second_stats", segment_stats(mdp, self.second, values))

    def __len__(self) -> int:
        return len(self.first)

    @property
    def length(self) -> int:
        """L, transitions per segment."""
        return self.first.length

    def pair(
        self, conn: sqlite3.Connection, pair_id: int
    ) -> tuple[Segments, Segments, SegmentStats, SegmentStats]:
        """Pair ``pair_id`` of the pool (``conn`` unused: the pool is in memory)."""
        i = [pair_id]
        return (
            self.first[i],
            self.second[i],
            segment_stats(self.mdp, self.first[i], self.values),
            segment_stats(self.mdp, self.second[i], self.values),
        )

    @classmethod
    def sample(
        cls,
        n: int,
        rng: np.random.Generator,
        *,
        board: Board | None = None,
        length: int = DEFAULT_SEGMENT_LENGTH,
    ) -> PairPool:
        """``n`` pairs from :func:`rlhf.segments.sample_pairs` on ``board`` (default: the delivery task),
        start states uniform over D0, uniformly random actions."""
        if n < 1:
            raise ValueError(f"PairPool.sample: expected n >= 1 pairs, got {n}")
        board = delivery_task() if board is None else board
        mdp = compile_board(board)
        first, second = sample_pairs(
            mdp.transition_sparse,
            n,
            rng,
            length=length,
            start_dist=mdp.initial_state_dist,
            terminal_mask=mdp.terminal_mask,
        )
        return cls(board, first, second)

    @classmethod
    def from_dataset(cls, path: str | os.PathLike[str], board: Board | None = None) -> PairPool:
        """The pairs of a :class:`rlhf.datasets.PreferenceDataset` file (its labels are ignored).

        The file is treated as untrusted (:func:`elicitation.pairs_file.read_pair_segments`): anything
        but a well-formed dataset of possible paths on ``board`` is one ``ValueError`` naming the file.
        """
        from elicitation.pairs_file import read_pair_segments

        board = delivery_task() if board is None else board
        mdp = compile_board(board)
        first, second = read_pair_segments(path, mdp.n_states, mdp.n_actions)
        try:
            return cls(board, first, second)
        except ValueError as e:
            raise ValueError(f"{Path(path)}: {e}") from None
