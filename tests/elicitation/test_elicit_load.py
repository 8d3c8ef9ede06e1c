"""Load test on loopback: the real server (waitress, 8 worker threads), 50 concurrent simulated participants × 40 answers
each; afterwards the database holds exactly the answers that were sent — nothing lost, nothing
duplicated — and the retried duplicates were all refused with 409."""

from __future__ import annotations

import http.client
import json
import socket
import threading
import urllib.error
import urllib.request
from collections import Counter

from elicit_helpers import rows

from elicitation import CHOICES, ServerThread

N_PARTICIPANTS = 50
N_ANSWERS = 40
TIMEOUT_S = 20.0


def _post(url: str, body: dict) -> tuple[int, dict]:
    req = urllib.request.Request(
        url, data=json.dumps(body).encode(), headers={"Content-Type": "application/json"}, method="POST"
    )
    try:
        with urllib.request.urlopen(req, timeout=TIMEOUT_S) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        raw = e.read()
        try:
            return e.code, json.loads(raw)
        except ValueError:  # waitress's own refusals (413 before the body is read) are plain text
            return e.code, {"error": raw.decode(errors="replace")}


def test_fifty_concurrent_participants_lose_and_duplicate_nothing(make_app, db_path):
    app = make_app(
        comprehension_check=False,
        n_pairs=N_ANSWERS,
        participants_per_minute=0,
        participants_per_minute_per_client=0,
    )
    sent: dict[str, dict[int, str]] = {}
    statuses: Counter[int] = Counter()
    errors: list[BaseException] = []
    lock = threading.Lock()
    start = threading.Barrier(N_PARTICIPANTS, timeout=TIMEOUT_S)

    def participant(i: int, base: str) -> None:
        try:
            status, p = _post(f"{base}/api/participants", {"external_id": f"sim-{i}"})
            assert status == 201, p
            start.wait()  # all participants answer at the same time
            mine: dict[int, str] = {}
            for k, pair in enumerate(p["pairs"]):
                choice = CHOICES[(i + k) % len(CHOICES)]
                status, body = _post(
                    f"{base}/api/answers",
                    {"participant": p["participant"], "pair": pair, "choice": choice, "response_ms": 10 * k},
                )
                with lock:
                    statuses[status] += 1
                assert status == 201, body
                mine[pair] = choice
                if k % 10 == 0:  # a double click: the same answer again must be refused
                    status, body = _post(
                        f"{base}/api/answers",
                        {"participant": p["participant"], "pair": pair, "choice": choice},
                    )
                    with lock:
                        statuses[status] += 1
            with lock:
                sent[p["participant"]] = mine
        except BaseException as e:  # reported by the main thread
            with lock:
                errors.append(e)
            start.abort()

    with ServerThread(app) as server:
        threads = [
            threading.Thread(target=participant, args=(i, server.url), daemon=True)
            for i in range(N_PARTICIPANTS)
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=120)
        assert not any(t.is_alive() for t in threads), "simulated participants did not finish in time"
    assert not errors, errors[0]

    assert len(sent) == N_PARTICIPANTS
    assert statuses[201] == N_PARTICIPANTS * N_ANSWERS
    assert statuses[409] == N_PARTICIPANTS * (N_ANSWERS // 10)
    stored = rows(
        db_path,
        "SELECT p.token, x.pair_id, x.choice FROM answers x JOIN participants p ON p.id = x.participant_id",
    )
    assert len(stored) == N_PARTICIPANTS * N_ANSWERS
    assert len({(t, pair) for t, pair, _ in stored}) == len(stored)  # no duplicates
    got: dict[str, dict[int, str]] = {}
    for tok, pair, choice in stored:
        got.setdefault(tok, {})[pair] = choice
    assert got == sent  # nothing lost, nothing changed
    assigned = rows(
        db_path, "SELECT p.token, a.pair_id FROM assignments a JOIN participants p ON p.id = a.participant_id"
    )
    assert {(t, pair) for t, pair in assigned} == {(t, pair) for t, pair, _ in stored}
    conds = Counter(c for (c,) in rows(db_path, "SELECT condition FROM participants"))
    assert max(conds.values()) - min(conds.values()) <= 1  # block-balanced assignment
    assert set(statuses) <= {201, 409}


def test_the_real_server_refuses_oversized_and_chunked_bodies(make_app, db_path):
    """What the test client cannot show: a real socket, a body larger than the limit with and without
    Content-Length (chunked), is refused with 413 by waitress before it is buffered (a body of spaces
    within the limit with 400 by the app) and nothing is stored."""
    app = make_app(comprehension_check=False, max_content_length=4096)

    with ServerThread(app) as server:
        status, p = _post(f"{server.url}/api/participants", {})
        assert status == 201
        # Only the headers are sent: the 413 comes before any of the announced 100 kB is read.
        with socket.create_connection(("127.0.0.1", server.port), timeout=TIMEOUT_S) as sock:
            sock.sendall(
                b"POST /api/answers HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                b"Content-Length: 100000\r\n\r\n"
            )
            assert sock.recv(4096).startswith(b"HTTP/1.1 413 ")
        # Chunked (no Content-Length): one 6 kB chunk, sent whole before the server answers (so the
        # client is not cut off mid-send), is refused; 2 kB of spaces reach the app and are not JSON.
        for size, want in ((6000, b"413"), (2000, b"400")):
            with socket.create_connection(("127.0.0.1", server.port), timeout=TIMEOUT_S) as sock:
                sock.sendall(
                    b"POST /api/answers HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                    b"Transfer-Encoding: chunked\r\n\r\n"
                    + f"{size:x}\r\n".encode()
                    + b" " * size
                    + b"\r\n0\r\n\r\n"
                )
                assert sock.recv(4096).split(b" ", 2)[1] == want
        ok = json.dumps({"participant": p["participant"], "pair": p["pairs"][0], "choice": "same"}).encode()
        conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=TIMEOUT_S)
        try:
            conn.request(
                "POST",
                "/api/answers",
                body=iter([ok[:10], ok[10:]]),
                encode_chunked=True,
                headers={"Content-Type": "application/json", "Transfer-Encoding": "chunked"},
            )
            assert conn.getresponse().status == 201
        finally:
            conn.close()
    assert rows(db_path, "SELECT choice FROM answers") == [("same",)]
