"""The production server (waitress, started for real on loopback): half-sent requests do not take
threads, idle connections are closed after the timeout, and the app's refusals (deep JSON, foreign
Origin, Host, Content-Type, rate limit) hold over real sockets; the access log is redacted and the
`Server` header says nothing."""

from __future__ import annotations

import json
import logging
import socket
import threading
import urllib.error
import urllib.request

import pytest
from elicit_helpers import TOKEN, count

from elicitation import ServerThread

CLIENT_TIMEOUT_S = 30.0  # only a safety net: a hung server fails the test instead of hanging it
PARTIAL = b"POST /api/participants HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\nX-Slow: "


def request(
    url: str, body: bytes | None = None, headers: dict[str, str] | None = None, method: str | None = None
):
    """(status, headers, body) of one request; HTTP errors are returned, not raised."""
    req = urllib.request.Request(url, data=body, headers=headers or {}, method=method)
    try:
        with urllib.request.urlopen(req, timeout=CLIENT_TIMEOUT_S) as r:
            return r.status, r.headers, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.headers, e.read()


def post_json(url: str, body: bytes | dict, **headers: str):
    data = body if isinstance(body, bytes) else json.dumps(body).encode()
    return request(url, data, {"Content-Type": "application/json", **headers}, "POST")


def half_sent(port: int, n: int) -> list[socket.socket]:
    """``n`` connections that send the start of a request's headers and then nothing."""
    socks = []
    for _ in range(n):
        s = socket.create_connection(("127.0.0.1", port), timeout=CLIENT_TIMEOUT_S)
        s.sendall(PARTIAL)
        socks.append(s)
    return socks


def closed_by_server(s: socket.socket) -> bool:
    """Waits (at most the client timeout) for the server to close ``s``."""
    try:
        return s.recv(1024) == b""
    except ConnectionResetError:
        return True
    except TimeoutError:
        return False


@pytest.fixture
def app(make_app):
    return make_app(comprehension_check=False)


def test_half_sent_requests_take_no_threads_and_idle_ones_are_closed(app):
    with ServerThread(app, threads=4, channel_timeout_s=2, cleanup_interval_s=1) as server:
        assert request(f"{server.url}/healthz")[0] == 200
        threads_before = threading.active_count()
        socks = half_sent(server.port, 200)
        try:
            assert threading.active_count() <= threads_before  # a fixed pool: nothing per connection
            status, _, body = request(f"{server.url}/healthz")  # served while the 200 hang
            assert status == 200 and json.loads(body) == {"ok": True}
            assert threading.active_count() <= threads_before
            assert all(closed_by_server(s) for s in socks)  # idle for the timeout: closed
        finally:
            for s in socks:
                s.close()
        assert request(f"{server.url}/healthz")[0] == 200


def test_past_the_connection_limit_a_request_waits_until_idle_connections_are_closed(app):
    with ServerThread(
        app, threads=2, connection_limit=20, channel_timeout_s=1, cleanup_interval_s=1
    ) as server:
        socks = half_sent(server.port, 40)
        try:
            assert request(f"{server.url}/healthz")[0] == 200
        finally:
            for s in socks:
                s.close()


def test_a_request_with_oversized_headers_gets_431(app):
    with ServerThread(app, max_header_bytes=2048) as server:
        status, _, _ = request(f"{server.url}/healthz", headers={"X-Big": "x" * 5000})
        assert status == 431


def test_deep_json_is_a_400_with_a_json_error_over_a_real_socket(app, db_path):
    deep = b"[" * 5000 + b"]" * 5000
    with ServerThread(app) as server:
        status, _, body = post_json(f"{server.url}/api/participants", {})
        token = json.loads(body)["participant"]
        for url in ("/api/answers", "/api/participants"):
            status, headers, body = post_json(server.url + url, deep)
            assert status == 400 and headers["Content-Type"] == "application/json"
            assert "nested 5000 levels deep" in json.loads(body)["error"]
        nested = b'{"participant": "' + token.encode() + b'", "pair": ' + b"[" * 300 + b"]" * 300 + b"}"
        assert post_json(f"{server.url}/api/answers", nested)[0] == 400
    assert count(db_path) == 0 and count(db_path, "participants") == 1


def test_cross_site_requests_foreign_hosts_and_plain_text_bodies_are_refused(app, db_path):
    with ServerThread(app) as server:
        origin = f"http://127.0.0.1:{server.port}"
        assert post_json(f"{server.url}/api/participants", {}, Origin="http://evil.example")[0] == 403
        assert post_json(f"{server.url}/api/participants", {}, Origin="null")[0] == 403
        assert request(f"{server.url}/start", b"", {"Origin": "http://evil.example"}, "POST")[0] == 403
        # what a foreign page can send without a preflight: text/plain
        assert (
            request(f"{server.url}/api/participants", b"{}", {"Content-Type": "text/plain"}, "POST")[0] == 415
        )
        assert request(f"{server.url}/", headers={"Host": "evil.example"})[0] == 400
        assert count(db_path, "participants") == 0
        assert post_json(f"{server.url}/api/participants", {}, Origin=origin)[0] == 201
        status, _, _ = request(
            f"{server.url}/start", b"", {"Origin": origin, "Referer": origin + "/"}, "POST"
        )
        assert status == 200  # followed the 303 to the instructions
    assert count(db_path, "participants") == 2


def test_participant_creation_gets_429_with_retry_after(make_app, db_path):
    app = make_app(
        comprehension_check=False, participants_per_minute=100, participants_per_minute_per_client=3
    )
    with ServerThread(app) as server:
        statuses = [post_json(f"{server.url}/api/participants", {})[0] for _ in range(3)]
        status, headers, body = post_json(f"{server.url}/api/participants", {})
    assert statuses == [201] * 3
    assert status == 429 and int(headers["Retry-After"]) >= 1 and "try again" in json.loads(body)["error"]
    assert count(db_path, "participants") == 3


def test_no_server_banner_and_a_redacted_access_log(app, caplog):
    with ServerThread(app, access_log=True) as server, caplog.at_level(logging.INFO, "elicitation.access"):
        _, headers, body = post_json(f"{server.url}/api/participants", {})
        p = json.loads(body)["participant"]
        assert request(f"{server.url}/p/{p}/instructions")[0] == 200
        assert request(f"{server.url}/api/participants/{p}")[0] == 200
        assert request(f"{server.url}/summary?token={TOKEN}")[0] == 200
        assert request(f"{server.url}/api/summary", headers={"Authorization": f"Bearer {TOKEN}"})[0] == 200
        assert request(f"{server.url}/?PROLIFIC_PID=person-42")[0] == 200
        for h in (headers, request(f"{server.url}/nope")[1]):
            assert "Server" not in h
            assert not any(w in str(h).lower() for w in ("werkzeug", "python", "waitress"))
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]  # e.g. a worker racing the stop
    lines = [r.getMessage() for r in caplog.records if r.name == "elicitation.access"]
    assert len(lines) >= 6
    log = "\n".join(lines)
    assert p not in log and TOKEN not in log and "person-42" not in log
    assert '"GET /p/[redacted]/instructions" 200' in log
    assert '"GET /summary?token=[redacted]" 200' in log
    assert '"POST /api/participants" 201' in log


@pytest.mark.parametrize(
    "limit, soft, hard, want",
    [
        (1000, 20000, 20000, (1000, 20000)),  # enough already: untouched
        (1000, 1024, 4096, (1000, 1064)),  # raised to what is needed
        (1000, 256, -1, (1000, 1064)),  # hard limit unlimited (RLIM_INFINITY)
        (1000, 256, 512, (448, 512)),  # the hard limit caps it: fewer connections
        (10, 8, 8, (1, 8)),  # never below one connection
    ],
)
def test_the_connection_limit_fits_the_open_files_limit(limit, soft, hard, want):
    from elicitation.server import fd_budget

    assert fd_budget(limit, soft, hard) == want
