"""Token-bucket rate limits: one global bucket and one bucket per client address.

A bucket holds up to ``per_minute`` tokens and refills at ``per_minute / 60`` tokens a second; an
action takes one token from the global bucket *and* one from its client's, or is refused with the time
until both would have one. So a burst of ``per_minute`` is allowed, and the long-run rate is at most
``per_minute``. Per-client buckets are kept for the ``max_clients`` most recently seen addresses; a
forgotten client starts again with a full bucket, which can never exceed the global limit.
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass


@dataclass
class _Bucket:
    tokens: float
    updated: float


class RateLimiter:
    """Thread-safe global + per-client token buckets.

    Args:
        per_minute: global limit (actions per minute, also the burst size); 0 = no global limit.
        per_client_per_minute: the same for each client address; 0 = no per-client limit.
        clock: seconds, monotonic (injectable for tests).
        max_clients: how many client buckets are remembered (least recently used ones are dropped).
    """

    def __init__(
        self,
        per_minute: int,
        per_client_per_minute: int,
        *,
        clock: Callable[[], float] = time.monotonic,
        max_clients: int = 4096,
    ) -> None:
        for name, value in (("per_minute", per_minute), ("per_client_per_minute", per_client_per_minute)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{name}: expected a whole number >= 0 (0 = no limit), got {value!r}")
        if max_clients < 1:
            raise ValueError(f"max_clients: expected at least 1, got {max_clients}")
        self.per_minute = per_minute
        self.per_client_per_minute = per_client_per_minute
        self._clock = clock
        self._max_clients = max_clients
        self._lock = threading.Lock()
        now = clock()
        self._global = _Bucket(float(per_minute), now)
        self._clients: OrderedDict[str, _Bucket] = OrderedDict()

    @staticmethod
    def _refill(bucket: _Bucket, capacity: int, now: float) -> None:
        bucket.tokens = min(float(capacity), bucket.tokens + (now - bucket.updated) * capacity / 60.0)
        bucket.updated = now

    def acquire(self, client: str) -> float | None:
        """Take one token for ``client``: ``None`` if allowed, else the seconds to wait (> 0)."""
        with self._lock:
            now = self._clock()
            checks: list[tuple[_Bucket, int]] = []
            if self.per_minute:
                checks.append((self._global, self.per_minute))
            if self.per_client_per_minute:
                bucket = self._clients.pop(client, None)
                if bucket is None:
                    bucket = _Bucket(float(self.per_client_per_minute), now)
                self._clients[client] = bucket  # most recently used last
                while len(self._clients) > self._max_clients:
                    self._clients.popitem(last=False)
                checks.append((bucket, self.per_client_per_minute))
            wait = 0.0
            for bucket, capacity in checks:
                self._refill(bucket, capacity, now)
                if bucket.tokens < 1.0:
                    wait = max(wait, (1.0 - bucket.tokens) * 60.0 / capacity)
            if wait > 0:
                return wait
            for bucket, _ in checks:
                bucket.tokens -= 1.0
            return None


def retry_after_header(wait_s: float) -> str:
    """The ``Retry-After`` value (whole seconds, at least 1) for a wait of ``wait_s`` seconds."""
    return str(max(1, math.ceil(wait_s)))
