"""A cell function for tests/rlhf/test_warm_workers.py (in its own module, so a worker process imports it)."""

from __future__ import annotations

import functools
import os
import time
from typing import Any

IMPORTED = time.time()
_SEEN: set[str] = set()


@functools.lru_cache(maxsize=8)
def _build(name: str) -> str:
    return name


def cell(c: dict[str, Any]) -> dict[str, Any]:
    started = time.time()
    name = c["mdp"]["name"]
    hit = name in _SEEN
    _SEEN.add(name)
    time.sleep(0.01)
    return {"i": c["i"], "name": _build(name), "pid": os.getpid(), "imported": IMPORTED, "started": started,
            "cache_hit": hit}  # fmt: skip
