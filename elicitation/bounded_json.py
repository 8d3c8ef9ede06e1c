"""JSON from untrusted sources (request bodies), bounded before it is parsed.

Python's ``json`` parser recurses once per nesting level: a body of 5,000 ``[`` raises
``RecursionError`` (an HTTP 500 in a web app) and a deep document can exhaust the stack. Here the size
in bytes is bounded and the bytes decoded; the nesting depth (measured first, in linear time, ignoring
brackets inside strings) and the parse (``NaN`` and ``Infinity`` refused) are :func:`rlhf.io.loads_json`'s.
"""

from __future__ import annotations

from typing import Any

from rlhf.io import json_depth, loads_json

__all__ = ["loads_bounded", "nesting_depth"]

nesting_depth = json_depth
"""The deepest nesting of ``[``/``{`` in a JSON text (:func:`rlhf.io.json_depth`)."""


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
    # A text of max_bytes bytes has at most max_bytes characters: the size bound above is the one.
    return loads_json(text, "the JSON document", max_chars=max_bytes, max_depth=max_depth)
