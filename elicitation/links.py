"""Short-lived signed download links for the researcher's export files.

The summary page is opened with the researcher token (``?token=`` or ``Authorization: Bearer``); its
download links must work however the page was opened, and must not copy the token itself into the
HTML. Each link carries ``expires`` (Unix time) and ``sig`` = HMAC-SHA256 over the export's name and
that time, under a key derived from the researcher token. A link opens one file, for ``ttl_s``
seconds; it cannot be altered to open another file or to last longer, and it gives no access to the
summary. It is stateless (nothing to store, nothing to revoke but by changing the token) and, unlike a
cookie session, is never sent by the browser on its own, so it adds nothing a foreign page could use.
"""

from __future__ import annotations

import hashlib
import hmac
import time
from collections.abc import Callable

DEFAULT_TTL_S = 600


class ExportLinks:
    """Signs and verifies ``(name, expires)`` pairs under a key derived from ``secret``."""

    def __init__(self, secret: str, ttl_s: int = DEFAULT_TTL_S, *, clock: Callable[[], float] = time.time):
        if ttl_s < 1:
            raise ValueError(f"ttl_s: expected at least 1 second, got {ttl_s}")
        self._key = hmac.new(secret.encode(), b"elicitation export links v1", hashlib.sha256).digest()
        self.ttl_s = ttl_s
        self._clock = clock

    def _sig(self, name: str, expires: int) -> str:
        return hmac.new(self._key, f"{name}\n{expires}".encode(), hashlib.sha256).hexdigest()

    def sign(self, name: str) -> dict[str, str]:
        """Query parameters ``{"expires", "sig"}`` for a link to ``name`` valid for ``ttl_s`` seconds."""
        expires = int(self._clock()) + self.ttl_s
        return {"expires": str(expires), "sig": self._sig(name, expires)}

    def verify(self, name: str, expires: str, sig: str) -> bool:
        """Whether ``(expires, sig)`` is a link this key signed for ``name`` that has not expired."""
        if not (expires.isascii() and expires.isdigit()) or len(expires) > 12 or len(sig) != 64:
            return False
        when = int(expires)
        if when < self._clock() or when > self._clock() + self.ttl_s + 1:
            return False
        return hmac.compare_digest(sig.encode(), self._sig(name, when).encode())
