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

How start cells and moves become states and actions is the domain's business: the caller passes a
:class:`SegmentDecoder` (for the delivery grid, :mod:`delivery_env.human` steps the compiled board and
offers ``load_human_condition(folder, condition, mdp)``). This module reads and checks the files, turns
``Y`` into labels and builds the :class:`~rlhf.datasets.PreferenceDataset`; it knows no grid.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from rlhf.datasets import PreferenceDataset, check_labels
from rlhf.io import DEFAULT_LIMITS, ReadLimits, check_int_range, read_npy
from rlhf.segments import Segments

__all__ = [
    "INT64_MAX",
    "INT64_MIN",
    "LABELS_SUFFIX",
    "PAIRS_SUFFIX",
    "SegmentDecoder",
    "find_human_conditions",
    "labels_path",
    "load_human_condition",
    "load_human_data",
    "load_npy",
    "pairs_path",
    "unpaired_human_files",
]

PAIRS_SUFFIX = "_full_filtered_segment_pairs.npy"
LABELS_SUFFIX = "_full_filtered_Y.npy"

INT64_MIN, INT64_MAX = int(np.iinfo(np.int64).min), int(np.iinfo(np.int64).max)
"""Range every cell and move must fit before it is cast to int64 (a uint64 >= 2**63 must not wrap)."""


class SegmentDecoder(Protocol):
    """Turns a domain's start cells and moves into state and action indices.

    Called with ``starts (M, 2)`` and ``moves (M, L, 2)`` int64 arrays and ``where`` (the prefix of its
    error messages); returns ``states (M, L + 1)`` and ``actions (M, L)``. A ``ValueError`` whose message
    starts with ``where`` and names ``row k`` is reported by pair and segment.
    """

    def __call__(
        self, starts: NDArray[np.int64], moves: NDArray[np.int64], where: str
    ) -> tuple[NDArray[np.int64], NDArray[np.int64]]: ...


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


def load_human_condition(
    folder: str | os.PathLike[str], condition: str, decode: SegmentDecoder
) -> PreferenceDataset:
    """Load one condition of the published human data as a :class:`PreferenceDataset`.

    Args:
        folder: the folder with ``<condition>_full_filtered_{segment_pairs,Y}.npy``.
        condition: e.g. ``"Regret-Privileged"``.
        decode: the domain's :class:`SegmentDecoder` (e.g. ``delivery_env.human.grid_decoder(mdp)``).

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
        check_int_range(pairs, f"{p_path}: cells and moves", INT64_MIN, INT64_MAX)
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
    flat = pairs.astype(np.int64).reshape(n * 2, length + 1, 2)
    # Row k of the flattened array is pair k // 2, segment k % 2; report errors by pair.
    try:
        states, actions = decode(flat[:, 0], flat[:, 1:], where="@")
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


def load_human_data(folder: str | os.PathLike[str], decode: SegmentDecoder) -> dict[str, PreferenceDataset]:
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
    return {c: load_human_condition(folder, c, decode) for c in conditions}


def _by_pair(msg: str) -> str:
    """Rewrite "row k" (a flattened segment index) as "pair k // 2, segment k % 2"."""

    def repl(mo: re.Match[str]) -> str:
        k = int(mo.group(1))
        return f"pair {k // 2} (segment {k % 2})"

    return re.sub(r"row (\d+)", repl, msg, count=1)
