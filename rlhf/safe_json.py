"""Safe reads of JSON text and files from others: size and nesting depth bounded before parsing, NaN
and Infinity refused, one ``ValueError`` naming the source per problem. Re-exported by :mod:`rlhf.io`,
the package's one door to files."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["MAX_JSON_CHARS", "MAX_JSON_DEPTH", "json_depth", "loads_json", "read_json"]

MAX_JSON_CHARS = 1 << 20
"""Longest JSON text :func:`loads_json` parses (1 Mi characters)."""
MAX_JSON_DEPTH = 64
"""Deepest nesting of arrays/objects :func:`loads_json` parses."""


def loads_json(
    data: str | bytes, where: str, *, max_chars: int = MAX_JSON_CHARS, max_depth: int = MAX_JSON_DEPTH
) -> Any:
    """``json.loads`` of JSON text (or its UTF-8 bytes, refused undecoded beyond ``4 * max_chars``) from
    others, size and nesting depth bounded first (no ``RecursionError``, no giant parse); NaN and
    Infinity are refused.

    Raises:
        ValueError: naming ``where`` and what was wrong.
    """
    if isinstance(data, bytes):
        if len(data) > 4 * max_chars:
            raise _json_too_large(where, len(data), max_chars)
        try:
            data = data.decode("utf-8")
        except UnicodeDecodeError as e:
            raise ValueError(f"{where}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    if not isinstance(data, str):
        raise ValueError(f"{where}: expected JSON text, got {type(data).__name__}")
    if len(data) > max_chars:
        raise ValueError(
            f"{where}: JSON text of {len(data):,} characters, more than the limit of {max_chars:,}"
        )
    depth = json_depth(data)
    if depth > max_depth:
        raise ValueError(f"{where}: JSON nested {depth} levels deep, more than the limit of {max_depth}")

    def refuse(token: str) -> Any:
        raise ValueError(f"{token} is not a JSON number")

    try:
        return json.loads(data, parse_constant=refuse)
    except json.JSONDecodeError as e:
        raise ValueError(f"{where}: not valid JSON ({e.msg} at line {e.lineno} column {e.colno})") from None
    except (ValueError, RecursionError) as e:
        raise ValueError(f"{where}: not valid JSON ({e})") from None


def _json_too_large(where: str, nbytes: int, max_chars: int) -> ValueError:
    return ValueError(
        f"{where}: {nbytes:,} bytes, more than JSON text within the limit of {max_chars:,} characters "
        "can take"
    )


_JSON_STRING = re.compile(r'"(?:(?=([^"\\]+))\1|\\.)*(")?', re.DOTALL)
"""A JSON string literal: runs of plain characters, each taken whole (the lookahead and backreference
make the run atomic, so the scan is linear), or escapes; group 2 is the closing quote, absent where the
string runs unterminated to the end of the text."""


def _drop_closed_string(m: re.Match[str]) -> str:
    return "" if m.group(2) is not None else m.group(0)


def json_depth(text: str) -> int:
    """The deepest nesting of ``[``/``{`` in JSON ``text``, not counting brackets inside strings.

    Linear in ``len(text)`` (vectorised count). Exact for valid JSON, and never an underestimate for
    invalid text (an unterminated string's brackets count), so a bound checked with it holds for
    whatever the parser would accept.
    """
    # Remove closed string literals (escapes included), then count brackets with a running sum.
    bare = _JSON_STRING.sub(_drop_closed_string, text)
    codes = np.frombuffer(bare.encode("utf-8", "replace"), dtype=np.uint8)
    step = np.zeros(codes.shape, dtype=np.int64)
    step[(codes == ord("[")) | (codes == ord("{"))] = 1
    step[(codes == ord("]")) | (codes == ord("}"))] = -1
    return int(np.cumsum(step).max(initial=0))


def read_json(
    path: str | os.PathLike[str], *, max_chars: int = MAX_JSON_CHARS, max_depth: int = MAX_JSON_DEPTH
) -> Any:
    """Read a JSON file with :func:`loads_json`'s bounds; ``ValueError`` naming the file on any failure."""
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > 4 * max_chars:
            raise _json_too_large(str(path), size, max_chars)
        data = path.read_bytes()
    except OSError as e:
        raise ValueError(f"{path}: cannot read ({e.strerror or e})") from None
    return loads_json(data, str(path), max_chars=max_chars, max_depth=max_depth)
