"""The published human preference data of the delivery task, as ``rlhf`` preference datasets.

The published format (``shared/data/human/README.md``; read by :mod:`rlhf.human`) stores each segment
as a start cell ``(row, col)`` and ``L`` moves ``(d_row, d_col)`` from
:data:`delivery_env.mdp.ACTION_DELTAS` (up, down, left, right = actions 0 … 3), with ``(0, 0)``
padding after the segment has entered a terminal cell. :func:`segments_from_moves` turns those into
state and action indices by stepping the compiled board (state ``row * width + col``);
:func:`load_human_condition` / :func:`load_human_data` read a folder of the format for one board.

A ``(0, 0)`` padding move is accepted only once the segment is in a terminal (absorbing) state; its
action index is then stored as :data:`PADDING_ACTION` (any action is a zero-feature self-loop there).
Ordinary moves after termination (the Trained/Question conditions store those) are kept as they are.

This module imports ``rlhf`` (the datasets it builds); ``import delivery_env`` does not import it.
"""

from __future__ import annotations

import functools
import os

import numpy as np
from numpy.typing import NDArray

from delivery_env.mdp import ACTION_DELTAS, DeliveryMDP
from rlhf.datasets import PreferenceDataset
from rlhf.human import INT64_MAX, INT64_MIN, SegmentDecoder
from rlhf.human import load_human_condition as _load_condition
from rlhf.human import load_human_data as _load_data
from rlhf.io import check_int_range

__all__ = ["PADDING_ACTION", "grid_decoder", "load_human_condition", "load_human_data", "segments_from_moves"]

PADDING_ACTION = 0
"""Action index stored for a ``(0, 0)`` padding move (inside the absorbing state any action is a no-op)."""


def _deterministic_successors(mdp: DeliveryMDP) -> NDArray[np.int64]:
    """``(S, A)``: the unique successor of every (state, action); ``ValueError`` if the MDP is stochastic."""
    p = np.asarray(mdp.transition_matrix, dtype=np.float64)
    nxt = p.argmax(axis=2)
    if not np.all(np.abs(p.max(axis=2) - 1.0) <= 1e-12):
        raise ValueError("the human-data importer needs a deterministic MDP (every P(s'|s,a) is 0 or 1)")
    out: NDArray[np.int64] = nxt.astype(np.int64)
    return out


def _check_arrays(
    cells: NDArray[np.integer], moves: NDArray[np.integer], where: str
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    cells, moves = np.asarray(cells), np.asarray(moves)
    for name, arr in (("cells", cells), ("moves", moves)):
        if arr.size and not np.issubdtype(arr.dtype, np.integer):
            raise ValueError(f"{where}: {name} must be integers, got dtype {arr.dtype}")
    if cells.ndim != 2 or cells.shape[1] != 2:
        raise ValueError(f"{where}: cells must have shape (M, 2) (row, col), got {cells.shape}")
    if moves.ndim != 3 or moves.shape[2] != 2 or moves.shape[0] != cells.shape[0] or moves.shape[1] < 1:
        raise ValueError(
            f"{where}: moves must have shape ({cells.shape[0]}, L, 2) with L >= 1 to match the cells, "
            f"got {moves.shape}"
        )
    # Compared in their own dtype first: a uint64 >= 2**63 would wrap in the cast (2**64 - 1 to -1, a move).
    cells = check_int_range(cells, f"{where}: cells", INT64_MIN, INT64_MAX) if cells.size else cells
    moves = check_int_range(moves, f"{where}: moves", INT64_MIN, INT64_MAX) if moves.size else moves
    return cells.astype(np.int64), moves.astype(np.int64)


def _start_states(cells: NDArray[np.int64], mdp: DeliveryMDP, where: str) -> NDArray[np.int64]:
    h, w = mdp.shape
    off = (cells[:, 0] < 0) | (cells[:, 0] >= h) | (cells[:, 1] < 0) | (cells[:, 1] >= w)
    if off.any():
        i = int(np.flatnonzero(off)[0])
        raise ValueError(
            f"{where}: start cell {tuple(int(x) for x in cells[i])} of row {i} is off the {h}x{w} board"
        )
    s: NDArray[np.int64] = cells[:, 0] * w + cells[:, 1]
    bad_start = ~(np.asarray(mdp.initial_state_dist, dtype=np.float64) > 0)[s]
    if bad_start.any():
        i = int(np.flatnonzero(bad_start)[0])
        raise ValueError(
            f"{where}: start cell {tuple(int(x) for x in cells[i])} of row {i} is a terminal or house cell "
            "(not a start state)"
        )
    return s


def segments_from_moves(
    cells: NDArray[np.integer],
    moves: NDArray[np.integer],
    mdp: DeliveryMDP,
    where: str = "segments",
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Turn start cells and ``(d_row, d_col)`` moves into state and action indices by stepping ``mdp``.

    Args:
        cells: ``(M, 2)`` start cells ``(row, col)``.
        moves: ``(M, L, 2)`` moves from :data:`~delivery_env.mdp.ACTION_DELTAS`, or ``(0, 0)`` once
            the segment is terminal.
        mdp: the compiled, deterministic board (its ``shape`` gives the grid).
        where: prefix of error messages (the file name).

    Returns:
        ``states (M, L + 1)`` and ``actions (M, L)``.

    Raises:
        ValueError: a stochastic MDP, a cell off the board, a start that is not a start state
            (terminal or house cell), a move that is not one of the four, or ``(0, 0)`` before the
            segment has terminated. The message gives the row (``M`` index) and the offending value.
    """
    nxt = _deterministic_successors(mdp)
    cells64, moves64 = _check_arrays(cells, moves, where)
    s = _start_states(cells64, mdp, where)
    terminal = np.asarray(mdp.terminal_mask, dtype=bool)
    # (M, L, 4): which of the four moves each entry is.
    match = (moves64[:, :, None, :] == ACTION_DELTAS[None, None, :, :]).all(axis=3)
    is_pad = (moves64 == 0).all(axis=2)
    invalid = ~match.any(axis=2) & ~is_pad
    if invalid.any():
        i, t = (int(x) for x in np.argwhere(invalid)[0])
        raise ValueError(
            f"{where}: move {t + 1} of row {i} is {tuple(int(x) for x in moves64[i, t])}, not one of "
            "(-1, 0) up, (1, 0) down, (0, -1) left, (0, 1) right (or (0, 0) padding after termination)"
        )
    actions = np.where(is_pad, PADDING_ACTION, match.argmax(axis=2)).astype(np.int64)
    m, length = moves64.shape[0], moves64.shape[1]
    states = np.empty((m, length + 1), dtype=np.int64)
    states[:, 0] = s
    for t in range(length):
        early = is_pad[:, t] & ~terminal[s]
        if early.any():
            i = int(np.flatnonzero(early)[0])
            raise ValueError(
                f"{where}: move {t + 1} of row {i} is (0, 0) padding but the segment has not entered a "
                "terminal cell yet"
            )
        s = nxt[s, actions[:, t]]
        states[:, t + 1] = s
    return states, actions


def _decode(
    starts: NDArray[np.int64], moves: NDArray[np.int64], where: str, *, mdp: DeliveryMDP
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    return segments_from_moves(starts, moves, mdp, where=where)


def grid_decoder(mdp: DeliveryMDP) -> SegmentDecoder:
    """The :class:`rlhf.human.SegmentDecoder` of a compiled board (:func:`segments_from_moves`)."""
    return functools.partial(_decode, mdp=mdp)


def load_human_condition(
    folder: str | os.PathLike[str], condition: str, mdp: DeliveryMDP
) -> PreferenceDataset:
    """One condition of the published human data on the board ``mdp`` (see :func:`rlhf.human.load_human_condition`)."""
    return _load_condition(folder, condition, grid_decoder(mdp))


def load_human_data(folder: str | os.PathLike[str], mdp: DeliveryMDP) -> dict[str, PreferenceDataset]:
    """Every condition in ``folder`` on the board ``mdp`` (see :func:`rlhf.human.load_human_data`)."""
    return _load_data(folder, grid_decoder(mdp))
