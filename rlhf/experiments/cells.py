"""Cells: JSON-able descriptions of units of work, their stable keys and their stored records.

A *cell* is a small JSON-able ``dict`` that fully describes one unit of work (an MDP, a dataset
size, a model, a seed, ...). Its key (:func:`cell_key`) names the file ``run_dir/cells/<key>.json``
in which :func:`rlhf.experiments.runner.run_cells` stores the finished cell with its result.
"""

from __future__ import annotations

import hashlib
import json
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from rlhf.io import json_default

__all__ = [
    "CELL_FORMAT_VERSION",
    "canonical_json",
    "cell_key",
    "cell_path",
    "cells_dir",
    "jsonable_result",
    "load_finished_cells",
    "read_record",
]

CELL_FORMAT_VERSION = 1
"""Version of the ``cells/<key>.json`` record format."""


def canonical_json(cell: Mapping[str, Any]) -> str:
    """The cell as canonical JSON: sorted keys, no spaces, no NaN (raises ``ValueError`` otherwise)."""
    if not isinstance(cell, Mapping):
        raise ValueError(f"cell: expected a dict of JSON values, got {type(cell).__name__}")
    try:
        return json.dumps(cell, sort_keys=True, separators=(",", ":"), allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ValueError(
            f"cell {cell!r} is not JSON-able ({e}); use str/int/float/bool/list/dict values"
        ) from None


def cell_key(cell: Mapping[str, Any]) -> str:
    """A stable file-name-safe key of a cell: the first 20 hex digits of SHA-256 of its canonical JSON.

    Key order and ``tuple``/``list`` spelling do not matter; any change of a value gives another key.
    """
    return hashlib.sha256(canonical_json(cell).encode()).hexdigest()[:20]


def cells_dir(run_dir: Path) -> Path:
    """``run_dir/cells``: where the finished cells' records are stored."""
    return Path(run_dir) / "cells"


def cell_path(run_dir: Path, cell: Mapping[str, Any]) -> Path:
    """Where :func:`run_cells` stores the result of ``cell``."""
    return cells_dir(run_dir) / f"{cell_key(cell)}.json"


def load_finished_cells(run_dir: Path) -> dict[str, dict[str, Any]]:
    """All finished cell records in ``run_dir/cells``: ``{key: {"cell", "result", "seconds", ...}}``.

    Unreadable files (which atomic writes should make impossible) are skipped with a warning.
    """
    out: dict[str, dict[str, Any]] = {}
    folder = cells_dir(run_dir)
    if not folder.is_dir():
        return out
    for path in sorted(folder.glob("*.json")):
        if path.name.startswith("."):
            continue
        record = read_record(path)
        if record is not None:
            out[path.stem] = record
    return out


def read_record(path: Path) -> dict[str, Any] | None:
    """A stored cell record, or ``None`` (with a warning) if the file is unreadable or not a record."""
    try:
        record = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        warnings.warn(f"{path}: unreadable cell record ({e}); the cell will be recomputed", stacklevel=3)
        return None
    if not isinstance(record, dict) or "cell" not in record or "result" not in record:
        warnings.warn(f"{path}: not a cell record; the cell will be recomputed", stacklevel=3)
        return None
    return record


def jsonable_result(result: Any, cell: Mapping[str, Any]) -> dict[str, Any]:
    """Round-trip a result through JSON so fresh and reloaded results are identical."""
    if not isinstance(result, Mapping):
        raise TypeError(
            f"cell {dict(cell)!r}: the cell function returned {type(result).__name__}, expected a dict"
        )
    out: dict[str, Any] = json.loads(json.dumps(dict(result), default=json_default))
    return out
