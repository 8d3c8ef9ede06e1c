"""Serving the app with waitress, a production WSGI server (pure Python), in the foreground or in a
background thread (tests, notebooks).

waitress reads requests on one event loop and runs the app on a fixed pool of ``threads`` workers, so
half-sent requests cost a buffer each, never a thread. Connections that stay idle for
``channel_timeout_s`` are closed; at most ``connection_limit`` are open at once (more wait in the
listen backlog); a request's headers are limited to ``max_header_bytes`` (431 beyond) and its body to
the app's ``MAX_CONTENT_LENGTH`` (413 beyond, before it is buffered). The ``Server`` header is not
sent. The access log (logger ``elicitation.access``) redacts tokens: participant ids in paths and
every query value.
"""

from __future__ import annotations

import logging
import re
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from typing import Any

from flask import Flask

ACCESS_LOG = logging.getLogger("elicitation.access")

_PARTICIPANT_PATH = re.compile(r"(/(?:p|api/participants)/)[^/?#\s\"]+")
_QUERY_VALUE = re.compile(r"([?&][^=&#\s\"]*=)[^&#\s\"]*")
_BEARER = re.compile(r"(Bearer\s+)\S+", re.IGNORECASE)
REDACTED = "[redacted]"


def redact(text: str) -> str:
    """``text`` with participant ids in paths (``/p/<id>``, ``/api/participants/<id>``), every query
    value (``?token=…``, signed links, platform ids) and Bearer tokens replaced by ``[redacted]``."""
    text = _PARTICIPANT_PATH.sub(rf"\g<1>{REDACTED}", text)
    text = _QUERY_VALUE.sub(rf"\g<1>{REDACTED}", text)
    return _BEARER.sub(rf"\g<1>{REDACTED}", text)


class RedactingFilter(logging.Filter):
    """A logging filter that passes every record with its message run through :func:`redact`."""

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        cleaned = redact(message)
        if cleaned != message:
            record.msg, record.args = cleaned, None
        return True


class AccessLogMiddleware:
    """WSGI middleware: one redacted line per request on :data:`ACCESS_LOG` (INFO)::

    127.0.0.1 "POST /p/[redacted]/answer" 303 0 4ms
    """

    def __init__(self, app: Callable[..., Iterable[bytes]]) -> None:
        self.app = app

    def __call__(self, environ: dict[str, Any], start_response: Callable[..., Any]) -> Iterable[bytes]:
        if not ACCESS_LOG.isEnabledFor(logging.INFO):
            return self.app(environ, start_response)
        t0 = time.perf_counter()
        seen: dict[str, str] = {}

        def recording_start_response(status: str, headers: list[tuple[str, str]], *exc: Any) -> Any:
            seen["status"] = status.split(" ", 1)[0]
            seen["length"] = next((v for k, v in headers if k.lower() == "content-length"), "-")
            return start_response(status, headers, *exc)

        try:
            return self.app(environ, recording_start_response)
        finally:
            path = environ.get("PATH_INFO", "")
            query = environ.get("QUERY_STRING", "")
            target = path + ("?" + query if query else "")
            ACCESS_LOG.info(
                '%s "%s %s" %s %s %dms',
                environ.get("REMOTE_ADDR", "-"),
                environ.get("REQUEST_METHOD", "-"),
                redact(target),
                seen.get("status", "-"),
                seen.get("length", "-"),
                round((time.perf_counter() - t0) * 1000),
            )


@dataclass(frozen=True)
class ServerSettings:
    """How the server runs (the app's own settings are :func:`elicitation.create_app`'s)."""

    host: str = "127.0.0.1"
    """Address to listen on."""
    port: int = 8000
    """TCP port; 0 picks a free one."""
    threads: int = 8
    """Worker threads running the app (a fixed pool)."""
    connection_limit: int = 1000
    """Most connections open at once; more wait in the listen backlog until one closes. Each open
    connection needs a file descriptor: the process' soft limit is raised for them if it is lower, and
    the limit is lowered (with a warning) where the hard limit does not allow that many."""
    channel_timeout_s: int = 30
    """Seconds a connection may stay idle (nothing received, no request running) before it is closed."""
    cleanup_interval_s: int | None = None
    """How often idle connections are looked for (default: ``channel_timeout_s / 2``, 1 to 30 s)."""
    max_header_bytes: int = 16384
    """Largest request line plus headers; larger requests get 431."""
    backlog: int = 1024
    """Listen backlog (connections the kernel queues before they are accepted)."""
    trusted_proxy: str | None = None
    """Address of a reverse proxy whose ``X-Forwarded-For``/``-Proto`` headers are believed (the client
    address then comes from them, e.g. for the per-client rate limit)."""
    access_log: bool = True
    """Log one redacted line per request (logger ``elicitation.access``)."""

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port: expected 0..65535, got {self.port}")
        for name in ("threads", "connection_limit", "channel_timeout_s", "max_header_bytes", "backlog"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected a whole number >= 1, got {value!r}")
        if self.cleanup_interval_s is not None and self.cleanup_interval_s < 1:
            raise ValueError(f"cleanup_interval_s: expected at least 1, got {self.cleanup_interval_s}")
        if self.max_header_bytes < 1024:
            raise ValueError(f"max_header_bytes: expected at least 1024, got {self.max_header_bytes}")

    @property
    def cleanup_interval(self) -> int:
        if self.cleanup_interval_s is not None:
            return self.cleanup_interval_s
        return max(1, min(30, self.channel_timeout_s // 2))


FD_RESERVE = 64
"""File descriptors kept free beside the connections (listening sockets, database, logs, trigger)."""
SERVER_LOG = logging.getLogger("elicitation.server")


def fd_budget(connection_limit: int, soft: int, hard: int) -> tuple[int, int]:
    """``(connections, soft limit)``: the soft file-descriptor limit to set so that
    ``connection_limit`` connections fit beside :data:`FD_RESERVE` others (never above ``hard``; a
    negative limit means unlimited), and how many connections then fit."""
    unlimited = hard < 0
    needed = connection_limit + FD_RESERVE
    if soft >= 0 and soft >= needed:
        return connection_limit, soft
    new_soft = needed if unlimited else min(hard, needed)
    return min(connection_limit, max(1, new_soft - FD_RESERVE)), new_soft


def _fit_file_descriptors(settings: ServerSettings) -> ServerSettings:
    """Raise the soft limit on open files for ``settings.connection_limit`` connections, or lower the
    connection limit to what the hard limit allows (waitress would otherwise spin on ``EMFILE``)."""
    try:
        import resource
    except ImportError:  # not on POSIX
        return settings
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    limit, new_soft = fd_budget(settings.connection_limit, soft, hard)
    if new_soft != soft:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (new_soft, hard))
        except (ValueError, OSError):  # keep the old limit and fit the connections into it
            new_soft = soft
            limit = min(settings.connection_limit, max(1, soft - FD_RESERVE))
    if limit < settings.connection_limit:
        SERVER_LOG.warning(
            "connection limit lowered from %d to %d to fit the limit on open files (ulimit -n %d)",
            settings.connection_limit,
            limit,
            new_soft,
        )
        return replace(settings, connection_limit=limit)
    return settings


def _install_redaction() -> None:
    for name in ("waitress", "waitress.queue"):
        logger = logging.getLogger(name)
        if not any(isinstance(f, RedactingFilter) for f in logger.filters):
            logger.addFilter(RedactingFilter())


class Server:
    """A bound waitress server (made by :func:`make_server`): :meth:`run` serves until :meth:`stop`
    (from any thread) or Ctrl-C/SIGTERM (:meth:`run_until_stopped`)."""

    def __init__(self, inner: Any, socket_map: dict[int, Any], settings: ServerSettings) -> None:
        self._inner = inner
        self._map = socket_map
        self.settings = settings
        listen = getattr(inner, "effective_listen", None) or [(inner.effective_host, inner.effective_port)]
        self.host, self.port = str(listen[0][0]), int(listen[0][1])
        self._dispatcher = inner.task_dispatcher

    def run(self) -> None:
        """Serve until :meth:`stop` or Ctrl-C (after which the worker threads have been shut down)."""
        self._inner.run()

    def stop(self) -> None:
        """End :meth:`run` from another thread: the worker threads finish the requests they are running
        and stop, then every socket is closed inside the event loop (through waitress's trigger), which
        then has nothing left to wait on."""
        from waitress.trigger import trigger

        self._dispatcher.shutdown(timeout=5)

        def close_all(_: Any = None) -> None:
            for dispatcher in list(self._map.values()):
                dispatcher.close()

        pulls = [d for d in self._map.values() if isinstance(d, trigger)]
        if pulls:
            pulls[0].pull_trigger(close_all)

    def close(self) -> None:
        """Close every socket and stop the worker threads (after :meth:`run` has returned)."""
        for dispatcher in list(self._map.values()):
            dispatcher.close()
        self._dispatcher.shutdown(timeout=5)

    def run_until_stopped(self) -> None:
        """:meth:`run` until Ctrl-C or SIGTERM (in the main thread), then :meth:`close`."""
        import signal

        previous = None
        if threading.current_thread() is threading.main_thread():

            def terminate(_signum: int, _frame: Any) -> None:
                raise KeyboardInterrupt

            previous = signal.signal(signal.SIGTERM, terminate)
        try:
            self.run()
        finally:
            if previous is not None:
                signal.signal(signal.SIGTERM, previous)
            self.close()


def make_server(app: Flask, settings: ServerSettings | None = None) -> Server:
    """A bound waitress server for ``app``, not yet serving (see :class:`Server`).

    Raises:
        OSError: the address cannot be bound (one line: address and reason).
    """
    import waitress

    s = _fit_file_descriptors(ServerSettings() if settings is None else settings)
    _install_redaction()
    wsgi: Any = AccessLogMiddleware(app) if s.access_log else app
    proxy: dict[str, Any] = {}
    if s.trusted_proxy:
        proxy = {
            "trusted_proxy": s.trusted_proxy,
            "trusted_proxy_headers": {"x-forwarded-for", "x-forwarded-proto"},
            "clear_untrusted_proxy_headers": True,
        }
    socket_map: dict[int, Any] = {}
    try:
        inner = waitress.create_server(
            wsgi,
            map=socket_map,
            host=s.host,
            port=s.port,
            threads=s.threads,
            connection_limit=s.connection_limit,
            channel_timeout=s.channel_timeout_s,
            cleanup_interval=s.cleanup_interval,
            max_request_header_size=s.max_header_bytes,
            max_request_body_size=int(app.config["MAX_CONTENT_LENGTH"]),
            backlog=s.backlog,
            ident="",  # no Server header
            asyncore_use_poll=True,  # select() fails beyond 1024 file descriptors
            expose_tracebacks=False,
            **proxy,
        )
    except OSError as e:
        raise OSError(f"cannot listen on {s.host}:{s.port} ({e.strerror or e})") from None
    return Server(inner, socket_map, s)


class ServerThread:
    """Serve ``app`` with waitress in a daemon thread; ``port=0`` picks a free port.

    Use as a context manager, or call :meth:`start` and :meth:`stop`. Keyword arguments are
    :class:`ServerSettings` fields (``access_log`` defaults to off here).
    """

    def __init__(self, app: Flask, host: str = "127.0.0.1", port: int = 0, **settings: Any) -> None:
        settings.setdefault("access_log", False)
        self.server = make_server(app, ServerSettings(host=host, port=port, **settings))
        self.host = host
        self.port = self.server.port
        self._thread = threading.Thread(target=self.server.run, name="elicitation-server", daemon=True)

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def start(self) -> ServerThread:
        self._thread.start()
        return self

    def stop(self) -> None:
        self.server.stop()
        self._thread.join(timeout=10)
        self.server.close()

    def __enter__(self) -> ServerThread:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def serve(app: Flask, settings: ServerSettings | None = None) -> None:
    """Serve ``app`` until interrupted (Ctrl-C or SIGTERM); requests in progress are finished."""
    make_server(app, settings).run_until_stopped()
