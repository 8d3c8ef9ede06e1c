"""Importer for the published human-preference format (thesis §3; ``shared/data/human/README.md``).

A folder holds, per elicitation condition ``C``:

* ``C_full_filtered_segment_pairs.npy`` — int, ``(N, 2, L + 1, 2)`` (L = 3 in the published data):
  for pair ``i`` and segment ``j`` (0 = first/left, 1 = second/right), row 0 is the start cell
  ``(row, col)`` and rows ``1 … L`` are the actions as ``(d_row, d_col)`` moves: ``(−1, 0)`` up,
  ``(1, 0)`` down, ``(0, −1)`` left, ``(0, 1)`` right (action indices 0 … 3). ``(0, 0)`` pads a
  segment after it has entered a terminal cell.
* ``C_full_filtered_Y.npy`` — float ``(N,)``: **1 = the second segment was preferred**, 0 = the first,
  0.5 = "same". The dataset label is therefore ``P(first ≻ second) = 1 − Y``.
* ``C_full_filtered_X.npy`` — precomputed statistics. **Never read here**: everything is recomputed
  from the segments and the board, so other datasets need not have it.

States are found by stepping the (deterministic) MDP arrays from the start cell, with state index
``row * width + col``. A ``(0, 0)`` padding move is accepted only once the segment is in a terminal
(absorbing) state; its action index is then stored as 0 (any action is a zero-feature self-loop there).
Ordinary moves after termination (the Trained/Question conditions store those) are kept as they are.

``rlhf`` never imports the domain package: the caller passes the compiled MDP (any object with
``transition_matrix``, ``terminal_mask`` and ``initial_state_dist``) and the grid shape.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rlhf.datasets import PreferenceDataset, check_labels
from rlhf.io import DEFAULT_LIMITS, ReadLimits, check_int_range, read_npy
from rlhf.segments import Segments
from rlhf.types import TabularMDP

PAIRS_SUFFIX = "_full_filtered_segment_pairs.npy"
LABELS_SUFFIX = "_full_filtered_Y.npy"

MOVES: NDArray[np.int64] = np.array([(-1, 0), (1, 0), (0, -1), (0, 1)], dtype=np.int64)
"""``(4, 2)``: the ``(d_row, d_col)`` of actions 0 … 3 (up, down, left, right)."""
MOVES.flags.writeable = False
_INT64_MIN, _INT64_MAX = int(np.iinfo(np.int64).min), int(np.iinfo(np.int64).max)
PADDING_ACTION = 0
"""Action index stored for a ``(0, 0)`` padding move (inside the absorbing state any action is a no-op)."""


def pairs_path(folder: str | os.PathLike[str], condition: str) -> Path:
    """``folder / (condition + "_full_filtered_segment_pairs.npy")``."""
    return Path(folder) / f"{condition}{PAIRS_SUFFIX}"


def labels_path(folder: str | os.PathLike[str], condition: str) -> Path:
    """``folder / (condition + "_full_filtered_Y.npy")``."""
    return Path(folder) / f"{condition}{LABELS_SUFFIX}"


def _check_folder(folder: str | os.PathLike[str]) -> Path:
    path = Path(folder)
    if not path.is_dir():
        raise ValueError(f"{path}: not a directory")
    return path


def find_human_conditions(folder: str | os.PathLike[str]) -> list[str]:
    """Conditions ``C`` (sorted) for which both ``C_full_filtered_segment_pairs.npy`` and
    ``C_full_filtered_Y.npy`` exist in ``folder``.

    Raises:
        ValueError: if ``folder`` is not a directory.
    """
    path = _check_folder(folder)
    found = []
    for p in path.glob(f"*{PAIRS_SUFFIX}"):
        cond = p.name[: -len(PAIRS_SUFFIX)]
        if cond and labels_path(path, cond).is_file():
            found.append(cond)
    return sorted(found)


def unpaired_human_files(folder: str | os.PathLike[str]) -> list[Path]:
    """Files of the human format in ``folder`` that lack their partner (pairs without Y or Y without
    pairs), sorted."""
    path = _check_folder(folder)
    out = []
    for p in path.glob(f"*{PAIRS_SUFFIX}"):
        if not labels_path(path, p.name[: -len(PAIRS_SUFFIX)]).is_file():
            out.append(p)
    for p in path.glob(f"*{LABELS_SUFFIX}"):
        if not pairs_path(path, p.name[: -len(LABELS_SUFFIX)]).is_file():
            out.append(p)
    return sorted(out)


def load_npy(path: str | os.PathLike[str], *, limits: ReadLimits = DEFAULT_LIMITS) -> NDArray[Any]:
    """Read one ``.npy`` array as a hostile file (:func:`rlhf.io.read_npy`: no pickles, a bounded header,
    plain bool/int/float/str dtypes, shape × itemsize bounded and checked against the file size).

    Raises:
        ValueError: naming the file (missing, empty, pickled objects, truncated or corrupt, too large,
            not a plain ``.npy`` array).
    """
    return read_npy(path, limits=limits)


def _deterministic_successors(mdp: TabularMDP) -> NDArray[np.int64]:
    """``(S, A)``: the unique successor of every (state, action); ``ValueError`` if the MDP is stochastic."""
    p = np.asarray(mdp.transition_matrix, dtype=np.float64)
    if p.ndim != 3 or p.shape[0] != p.shape[2]:
        raise ValueError(f"mdp.transition_matrix: expected shape (S, A, S), got {p.shape}")
    nxt = p.argmax(axis=2)
    if not np.all(np.abs(p.max(axis=2) - 1.0) <= 1e-12):
        raise ValueError("the human-data importer needs a deterministic MDP (every P(s'|s,a) is 0 or 1)")
    out: NDArray[np.int64] = nxt.astype(np.int64)
    return out


def segments_from_moves(
    cells: NDArray[np.integer],
    moves: NDArray[np.integer],
    mdp: TabularMDP,
    grid_shape: tuple[int, int],
    where: str = "segments",
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Turn start cells and ``(d_row, d_col)`` moves into state and action indices by stepping ``mdp``.

    Args:
        cells: ``(M, 2)`` start cells ``(row, col)``.
        moves: ``(M, L, 2)`` moves from :data:`MOVES`, or ``(0, 0)`` once the segment is terminal.
        mdp: deterministic MDP with ``transition_matrix (S, A, S)``, ``terminal_mask``, ``initial_state_dist``.
        grid_shape: ``(height, width)`` with ``height * width == S``.
        where: prefix of error messages (the file name).

    Returns:
        ``states (M, L + 1)`` and ``actions (M, L)``.

    Raises:
        ValueError: a cell off the board, a start that is not a start state (terminal or house cell),
            a move that is not one of the four, or ``(0, 0)`` before the segment has terminated. The
            message gives the row (``M`` index) and the offending value.
    """
    h, w = (int(x) for x in grid_shape)
    nxt = _deterministic_successors(mdp)
    s_count = nxt.shape[0]
    if h * w != s_count or h < 1 or w < 1:
        raise ValueError(f"grid_shape {grid_shape} does not match the MDP's {s_count} states")
    terminal = np.asarray(mdp.terminal_mask, dtype=bool)
    startable = np.asarray(mdp.initial_state_dist, dtype=np.float64) > 0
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
    cells = check_int_range(cells, f"{where}: cells", _INT64_MIN, _INT64_MAX) if cells.size else cells
    moves = check_int_range(moves, f"{where}: moves", _INT64_MIN, _INT64_MAX) if moves.size else moves
    cells = cells.astype(np.int64)
    moves = moves.astype(np.int64)
    m, length = moves.shape[0], moves.shape[1]

    off = (cells[:, 0] < 0) | (cells[:, 0] >= h) | (cells[:, 1] < 0) | (cells[:, 1] >= w)
    if off.any():
        i = int(np.flatnonzero(off)[0])
        raise ValueError(
            f"{where}: start cell {tuple(int(x) for x in cells[i])} of row {i} is off the {h}x{w} board"
        )
    s = cells[:, 0] * w + cells[:, 1]
    bad_start = ~startable[s]
    if bad_start.any():
        i = int(np.flatnonzero(bad_start)[0])
        raise ValueError(
            f"{where}: start cell {tuple(int(x) for x in cells[i])} of row {i} is a terminal or house cell "
            "(not a start state)"
        )
    # (M, L, 4): which of the four moves each entry is.
    match = (moves[:, :, None, :] == MOVES[None, None, :, :]).all(axis=3)
    is_pad = (moves == 0).all(axis=2)
    invalid = ~match.any(axis=2) & ~is_pad
    if invalid.any():
        i, t = (int(x) for x in np.argwhere(invalid)[0])
        raise ValueError(
            f"{where}: move {t + 1} of row {i} is {tuple(int(x) for x in moves[i, t])}, not one of "
            "(-1, 0) up, (1, 0) down, (0, -1) left, (0, 1) right (or (0, 0) padding after termination)"
        )
    actions = np.where(is_pad, PADDING_ACTION, match.argmax(axis=2))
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


def load_human_condition(
    folder: str | os.PathLike[str], condition: str, mdp: TabularMDP, grid_shape: tuple[int, int]
) -> PreferenceDataset:
    """Load one condition of the published human data as a :class:`PreferenceDataset`.

    Args:
        folder: the folder with ``<condition>_full_filtered_{segment_pairs,Y}.npy``.
        condition: e.g. ``"Regret-Privileged"``.
        mdp: the compiled, deterministic MDP of the board the data was collected on.
        grid_shape: ``(height, width)`` of that board.

    Returns:
        ``N`` pairs with labels ``1 − Y`` and metadata ``{"condition", "source", "format": "human"}``.

    Raises:
        ValueError: naming the file and the problem (wrong shapes or dtypes, labels outside [0, 1] or
            NaN, no rows, a length mismatch between the two files, cells off the board, a start in a
            terminal or house cell, a move that is not one of the four, padding before termination,
            empty, pickled, truncated or corrupt files).
    """
    folder = _check_folder(folder)
    p_path, y_path = pairs_path(folder, condition), labels_path(folder, condition)
    pairs = load_npy(p_path)
    y = load_npy(y_path)
    if pairs.dtype.kind not in "iu":
        raise ValueError(f"{p_path}: expected integer cells and moves, got dtype {pairs.dtype}")
    if pairs.size:  # in the file's own dtype: a uint64 >= 2**63 must not wrap into a valid move
        check_int_range(pairs, f"{p_path}: cells and moves", _INT64_MIN, _INT64_MAX)
    if pairs.ndim != 4 or pairs.shape[1] != 2 or pairs.shape[2] < 2 or pairs.shape[3] != 2:
        raise ValueError(f"{p_path}: expected shape (N, 2, L+1, 2) (e.g. (N, 2, 4, 2)), got {pairs.shape}")
    n = pairs.shape[0]
    if n == 0:
        raise ValueError(f"{p_path}: contains no preference pairs")
    if y.ndim != 1:
        raise ValueError(f"{y_path}: expected shape (N,) of labels, got {y.shape}")
    if y.shape[0] != n:
        raise ValueError(f"{y_path}: has {y.shape[0]} labels but {p_path.name} has {n} pairs")
    y = check_labels(y, str(y_path))
    length = pairs.shape[2] - 1
    flat = pairs.reshape(n * 2, length + 1, 2)
    # Row k of the flattened array is pair k // 2, segment k % 2; report errors by pair.
    try:
        states, actions = segments_from_moves(flat[:, 0], flat[:, 1:], mdp, grid_shape, where="@")
    except ValueError as e:
        msg = str(e)
        if msg.startswith("@: "):
            msg = _by_pair(msg[3:])
            raise ValueError(f"{p_path}: {msg}") from None
        raise
    states = states.reshape(n, 2, length + 1)
    actions = actions.reshape(n, 2, length)
    return PreferenceDataset(
        Segments(states[:, 0], actions[:, 0]),
        Segments(states[:, 1], actions[:, 1]),
        1.0 - y,
        {"condition": condition, "source": p_path.name, "format": "human"},
    )


def load_human_data(
    folder: str | os.PathLike[str], mdp: TabularMDP, grid_shape: tuple[int, int]
) -> dict[str, PreferenceDataset]:
    """Every condition of :func:`find_human_conditions` as ``condition -> PreferenceDataset``.

    Raises:
        ValueError: if the folder has no complete condition, if a pairs or labels file lacks its
            partner, or as :func:`load_human_condition`.
    """
    orphans = unpaired_human_files(folder)
    if orphans:
        raise ValueError(f"{orphans[0]}: has no matching segment_pairs/Y partner file")
    conditions = find_human_conditions(folder)
    if not conditions:
        raise ValueError(f"{folder}: no human preference data (no <C>{PAIRS_SUFFIX} with <C>{LABELS_SUFFIX})")
    return {c: load_human_condition(folder, c, mdp, grid_shape) for c in conditions}


def _by_pair(msg: str) -> str:
    """Rewrite "row k" (a flattened segment index) as "pair k // 2, segment k % 2"."""

    def repl(mo: re.Match[str]) -> str:
        k = int(mo.group(1))
        return f"pair {k // 2} (segment {k % 2})"

    return re.sub(r"row (\d+)", repl, msg, count=1)
