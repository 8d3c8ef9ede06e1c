"""Seeds of the experiments' random draws, derived from JSON-able descriptions of what is drawn.

Every random choice of a cell (its dataset, its learner's initialisation, its Q-learning run) is
seeded by a hash of what it is, never by the order cells run in, so a cell gives the same bytes in any
worker, backend or resumed run.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from typing import Any

__all__ = ["dataset_seed", "stable_seed"]


def stable_seed(*parts: Any) -> int:
    """A 63-bit seed from JSON-able parts (stable across processes and Python versions)."""
    text = json.dumps(parts, sort_keys=True, separators=(",", ":"))
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little") >> 1


def dataset_seed(mdp_spec: Mapping[str, Any], size: int, labels: str, seed: int) -> int:
    """The seed of one (MDP, size, label kind) dataset — shared by every model learning from it
    (a paired comparison)."""
    return stable_seed("dataset", dict(mdp_spec), int(size), labels, int(seed))
