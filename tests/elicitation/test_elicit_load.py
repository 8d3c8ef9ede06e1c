"""Load test on loopback: the real server (waitress, 8 worker threads), 50 concurrent simulated participants × 40 answers
each; afterwards the database holds exactly the answers that were sent — nothing lost, nothing
duplicated — and the retried duplicates were all refused with 409."""

from __future__ import annotations

import http.client
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import urllib.error
import urllib.request
from collections import Counter
from pathlib import Path

from elicit_helpers import rows

from elicitation import CHOICES, ServerThread

N_PARTICIPANTS = 50
N_ANSWERS = 40
TIMEOUT_S = 60.0  # a bound on a hang, not a speed check: the suite runs on loaded machines
SOCKET_TIMEOUT_S = 120.0
"""Bound on one socket wait in the body-limit test: only a hang fails it, not a slow, loaded machine."""
REPO = Path(__file__).resolve().parents[2]


def _post(url: str, body: dict, timeout: float = TIMEOUT_S) -> tuple[int, dict]:
    req = urllib.request.Request(
        url, data=json.dumps(body).encode(), headers={"Content-Type": "application/json"}, method="POST"
    )
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        raw = e.read()
        try:
            return e.code, json.loads(raw)
        except ValueError:  # waitress's own refusals (413 before the body is read) are plain text
            return e.code, {"error": raw.decode(errors="replace")}


def _status_code(sock: socket.socket) -> bytes:
    """The status code of the response on ``sock``, read up to the end of its status line however the
    bytes arrive (one ``recv`` may return part of a line on a loaded machine)."""
    data = b""
    while b"\r\n" not in data:
        try:
            more = sock.recv(4096)
        except ConnectionResetError:  # the server closed after answering; what arrived is kept
            more = b""
        if not more:
            break
        data += more
    line = data.split(b"\r\n", 1)[0]
    parts = line.split(b" ", 2)
    assert b"\r\n" in data and len(parts) >= 2 and parts[0] == b"HTTP/1.1", f"no status line: {data[:200]!r}"
    return parts[1]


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
        status, p = _post(f"{server.url}/api/participants", {}, timeout=SOCKET_TIMEOUT_S)
        assert status == 201
        # Only the headers are sent: the 413 comes before any of the announced 100 kB is read.
        with socket.create_connection(("127.0.0.1", server.port), timeout=SOCKET_TIMEOUT_S) as sock:
            sock.sendall(
                b"POST /api/answers HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                b"Content-Length: 100000\r\n\r\n"
            )
            assert _status_code(sock) == b"413"
        # Chunked (no Content-Length): one 6 kB chunk, sent whole before the server answers (so the
        # client is not cut off mid-send), is refused; 2 kB of spaces reach the app and are not JSON.
        for size, want in ((6000, b"413"), (2000, b"400")):
            with socket.create_connection(("127.0.0.1", server.port), timeout=SOCKET_TIMEOUT_S) as sock:
                sock.sendall(
                    b"POST /api/answers HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                    b"Transfer-Encoding: chunked\r\n\r\n"
                    + f"{size:x}\r\n".encode()
                    + b" " * size
                    + b"\r\n0\r\n\r\n"
                )
                assert _status_code(sock) == want
        ok = json.dumps({"participant": p["participant"], "pair": p["pairs"][0], "choice": "same"}).encode()
        conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=SOCKET_TIMEOUT_S)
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


def _start_command(db, *extra: str) -> tuple[subprocess.Popen, str]:
    """`train.py elicit` on a free port; returns the process and its base URL."""
    cmd = [
        sys.executable,
        str(REPO / "train.py"),
        "elicit",
        "--db",
        str(db),
        "--port",
        "0",
        "--pool-size",
        "100",
    ]
    cmd += [
        "--n-pairs",
        str(KILL_PAIRS),
        "--no-comprehension-check",
        "--token",
        "k" * 20,
        "--no-access-log",
        *extra,
    ]
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        cwd=REPO,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    for _ in range(20):
        m = re.match(r"participant link: (http://\S+)/", proc.stdout.readline())
        if m:
            return proc, m.group(1).replace("localhost", "127.0.0.1")
    proc.kill()
    raise AssertionError("the server printed no participant link")


KILL_PARTICIPANTS = 5
KILL_PAIRS = 40


def test_acknowledged_answers_survive_kill_9_and_the_study_continues(tmp_path):
    """kill -9 the real command while 5 participants answer at once: after a restart on the same
    database every acknowledged answer is there, nothing is duplicated, each participant's answers
    are a prefix of their order (at most one unacknowledged answer extra), and they can finish."""
    db = tmp_path / "study.sqlite"
    proc, base = _start_command(db)
    acked: dict[str, dict[int, str]] = {}
    unsure: dict[str, int] = {}
    lock = threading.Lock()
    enough = threading.Event()
    try:
        people = []
        for _ in range(KILL_PARTICIPANTS):
            status, p = _post(f"{base}/api/participants", {})
            assert status == 201, p
            people.append(p)
            acked[p["participant"]] = {}

        def answer_all(p: dict) -> None:
            for k, pair in enumerate(p["pairs"]):
                choice = CHOICES[k % len(CHOICES)]
                try:
                    status, body = _post(
                        f"{base}/api/answers",
                        {"participant": p["participant"], "pair": pair, "choice": choice},
                    )
                except (OSError, http.client.HTTPException):  # the server is gone
                    with lock:
                        unsure[p["participant"]] = pair
                    return
                assert status == 201, body
                with lock:
                    acked[p["participant"]][pair] = choice
                    if sum(map(len, acked.values())) >= 60:
                        enough.set()

        threads = [threading.Thread(target=answer_all, args=(p,), daemon=True) for p in people]
        for t in threads:
            t.start()
        assert enough.wait(timeout=180), "too few answers before the kill"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
        for t in threads:
            t.join(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    n_acked = sum(map(len, acked.values()))
    assert 60 <= n_acked < KILL_PARTICIPANTS * KILL_PAIRS

    proc, base = _start_command(db)
    try:
        for p in people:
            tok = p["participant"]
            with urllib.request.urlopen(f"{base}/api/participants/{tok}", timeout=TIMEOUT_S) as r:
                state = json.loads(r.read())
            answered = {int(k): v for k, v in state["answered"].items()}
            assert acked[tok].items() <= answered.items()  # nothing acknowledged is lost
            extra = set(answered) - set(acked[tok])
            assert extra <= ({unsure[tok]} if tok in unsure else set())
            assert set(answered) == set(p["pairs"][: len(answered)])  # a prefix of the order
            for k, pair in enumerate(p["pairs"][len(answered) :], start=len(answered)):
                status, body = _post(
                    f"{base}/api/answers",
                    {"participant": tok, "pair": pair, "choice": CHOICES[k % len(CHOICES)]},
                )
                assert status == 201, body
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
    stored = rows(db, "SELECT participant_id, pair_id FROM answers")
    assert len(stored) == len(set(stored)) == KILL_PARTICIPANTS * KILL_PAIRS
