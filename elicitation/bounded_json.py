"""JSON from untrusted sources, bounded before it is parsed.

Python's ``json`` parser recurses once per nesting level: a body of 5,000 ``[`` raises
``RecursionError`` (an HTTP 500 in a web app) and a deep document can exhaust the stack. Here the size
and the nesting depth are measured first, with a linear scan that ignores brackets inside strings, and
only a document within both bounds is handed to :func:`json.loads`. ``NaN`` and ``Infinity`` (which the
standard library accepts but JSON does not) are refused too.
"""

from __future__ import annotations

import json
import re
from typing import Any

_STRING = re.compile(r'"(?:[^"\\]|\\.)*"', re.DOTALL)
_BRACKET = re.compile(r"[\[\]{}]")


def nesting_depth(text: str) -> int:
    """The deepest nesting of ``[``/``{`` in ``text``, not counting brackets inside JSON strings.

    Linear in ``len(text)``; exact for valid JSON, and never an underestimate for invalid text (an
    unterminated string's brackets are counted), so a bound checked with it holds for whatever the
    parser would accept.
    """
    depth = deepest = 0
    for m in _BRACKET.finditer(_STRING.sub("", text)):
        if m.group() in "[{":
            depth += 1
            deepest = max(deepest, depth)
        else:
            depth -= 1
    return deepest


def _no_constants(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON number")


def loads_bounded(data: bytes | str, *, max_depth: int, max_bytes: int) -> Any:
    """Parse ``data`` (UTF-8 if bytes) as JSON, refusing it before parsing if it is larger than
    ``max_bytes`` or nested deeper than ``max_depth``.

    Raises:
        ValueError: a one-line message saying what is wrong (too large, too deep, not UTF-8, not JSON).
    """
    size = len(data.encode("utf-8", "surrogatepass") if isinstance(data, str) else data)
    if size > max_bytes:
        raise ValueError(f"the JSON document is {size} bytes, more than the {max_bytes} accepted")
    if isinstance(data, bytes):
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError:
            raise ValueError("the JSON document is not valid UTF-8") from None
    else:
        text = data
    depth = nesting_depth(text)
    if depth > max_depth:
        raise ValueError(
            f"the JSON document is nested {depth} levels deep, more than the {max_depth} accepted"
        )
    try:
        return json.loads(text, parse_constant=_no_constants)
    except json.JSONDecodeError as e:
        raise ValueError(f"not valid JSON ({e.msg} at line {e.lineno}, column {e.colno})") from None
    except (ValueError, RecursionError) as e:  # NaN/Infinity; an int too long to convert; belt and braces
        raise ValueError(f"not valid JSON ({e})") from None
