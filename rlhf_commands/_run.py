"""Flag handling shared by the commands: ``--quick`` defaults that never override an explicit flag."""

from __future__ import annotations

from typing import TypeVar

T = TypeVar("T")


def pick(value: T | None, quick: bool, *, default: T, quick_default: T) -> T:
    """The value of a flag whose default depends on ``--quick``: the flag if the user gave it (not
    ``None``), else ``quick_default`` with ``--quick`` and ``default`` without."""
    if value is not None:
        return value
    return quick_default if quick else default
