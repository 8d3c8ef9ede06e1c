"""Reading the segment pairs of a :class:`rlhf.datasets.PreferenceDataset` file that may be hostile.

``train.py elicit --pairs FILE`` shows the pairs of a file someone handed you. The file is read with
:func:`rlhf.io.read_npz` (a regular file of bounded size; a plain zip of real ``.npy`` members, sizes
and compression checked before anything is inflated, headers parsed and bounded before a byte of data
is read, no pickles), within the bounds below; then every array is checked against the layout
:meth:`~rlhf.datasets.PreferenceDataset.save` writes: integer states and actions range-checked in
their own dtype (``uint64`` values ≥ 2**63 included) before any cast, the metadata a bounded JSON
object (:func:`rlhf.io.loads_json`). Any problem is one ``ValueError`` naming the file and what is
wrong.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rlhf.io import ALLOWED_KINDS, ReadLimits, first_out_of_range, loads_json, read_npz
from rlhf.segments import Segments

MAX_FILE_BYTES = 256 * 2**20
"""Largest pairs file accepted."""
MAX_MEMBER_BYTES = 128 * 2**20
"""Largest data of one array accepted."""
MAX_TOTAL_BYTES = 256 * 2**20
"""Largest data of all arrays of the file together."""
MAX_METADATA_CHARS = 4 * 2**20
"""Longest ``metadata`` JSON text (4 Mi characters: 16 MiB as the UTF-32 of its ``.npy``)."""
MAX_METADATA_DEPTH = 64
FORMAT_VERSION = 1

LIMITS = ReadLimits(
    max_array_bytes=MAX_MEMBER_BYTES, max_total_bytes=MAX_TOTAL_BYTES, max_file_bytes=MAX_FILE_BYTES
)
"""The reader's bounds for a pairs file."""
KINDS = ALLOWED_KINDS | {"c", "S"}
"""Dtype kinds read: complex labels and bytes metadata reach the checks below, which name the key."""

_SEGMENT_KEYS = ("first_states", "first_actions", "second_states", "second_actions")
_KEYS = ("format_version", *_SEGMENT_KEYS, "labels", "metadata")


def _fail(path: Path, message: str) -> ValueError:
    return ValueError(f"{path}: {message}")


def _check_ids(path: Path, key: str, arr: NDArray[Any], upper: int, what: str) -> NDArray[np.int64]:
    if arr.ndim != 2 or arr.dtype.kind not in "iu":
        raise _fail(path, f"{key} must be a 2-D integer array, got {arr.dtype} {arr.shape}")
    bad = first_out_of_range(arr, 0, upper - 1)
    if bad is not None:
        row, _ = bad
        raise _fail(path, f"{key}: {what} {arr[bad]} in pair {row} is out of range, expected 0..{upper - 1}")
    return arr.astype(np.int64)


def read_pair_segments(
    path: str | os.PathLike[str], n_states: int, n_actions: int
) -> tuple[Segments, Segments]:
    """The ``(first, second)`` segments of a preference-dataset file, checked as described above.

    Args:
        path: the ``.npz`` file (labels are read but not used).
        n_states: states of the board the pairs are for (ids must be ``0 … n_states − 1``).
        n_actions: actions of that board.

    Raises:
        ValueError: one line naming the file and the problem.
        FileNotFoundError: the file does not exist.
    """
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such pairs file")
    arrays = read_npz(p, limits=LIMITS, kinds=KINDS)
    missing = [k for k in _KEYS if k not in arrays]
    if missing:
        raise _fail(p, f"not a preference dataset, missing keys {missing}")
    version = arrays["format_version"]
    if version.shape != () or version.dtype.kind not in "iu":
        raise _fail(p, f"format_version must be an integer scalar, got {version.dtype} {version.shape}")
    if int(version) != FORMAT_VERSION:
        raise _fail(p, f"unsupported format_version {int(version)} (this version reads {FORMAT_VERSION})")
    meta = arrays["metadata"]
    if meta.shape != (1,) or meta.dtype.kind != "U":
        raise _fail(p, f"metadata must be one JSON string, got {meta.dtype} {meta.shape}")
    metadata = loads_json(
        str(meta[0]), f"{p}: metadata", max_chars=MAX_METADATA_CHARS, max_depth=MAX_METADATA_DEPTH
    )
    if not isinstance(metadata, dict):
        raise _fail(p, f"metadata must be a JSON object, got {type(metadata).__name__}")
    segs = {}
    for key in _SEGMENT_KEYS:
        upper, what = (n_states, "state") if key.endswith("states") else (n_actions, "action")
        segs[key] = _check_ids(p, key, arrays[key], upper, what)
    n = segs["first_states"].shape[0]
    labels = arrays["labels"]
    if labels.shape != (n,) or labels.dtype.kind not in "fiub":
        raise _fail(p, f"labels must be {n} numbers, got {labels.dtype} {labels.shape}")
    try:
        first = Segments(segs["first_states"], segs["first_actions"])
        second = Segments(segs["second_states"], segs["second_actions"])
    except ValueError as e:
        raise _fail(p, str(e)) from None
    if len(first) != len(second) or first.length != second.length:
        raise _fail(
            p,
            f"first {first.states.shape} and second {second.states.shape} must hold the same number of "
            "segments of the same length",
        )
    return first, second
