"""`train.py elicit` and `train.py elicit-export` from the command line."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from elicit_helpers import count

import train
from rlhf.datasets import PreferenceDataset
from rlhf.segments import Segments

REPO = Path(__file__).resolve().parents[2]


def test_dry_run_creates_the_study_and_prints_the_links(tmp_path, capsys):
    db = tmp_path / "s.sqlite"
    argv = [
        "elicit",
        "--db",
        str(db),
        "--dry-run",
        "--pool-size",
        "60",
        "--n-pairs",
        "5",
        "--token",
        "t" * 20,
    ]
    assert train.main(argv) == 0
    out = capsys.readouterr().out
    assert "participant link: http://localhost:8000/" in out
    assert f"summary?token={'t' * 20}" in out
    assert count(db, "pairs") == 60
    # reopening with the same pairs is fine; with other pairs it is refused with one clear line
    assert train.main(argv) == 0
    assert train.main([*argv, "--seed", "1"]) == 2
    assert "other segment pairs" in capsys.readouterr().err


def test_generated_token_and_bad_arguments(tmp_path, capsys):
    db = tmp_path / "s.sqlite"
    assert train.main(["elicit", "--db", str(db), "--dry-run", "--pool-size", "50", "--n-pairs", "5"]) == 0
    token = re.search(r"summary\?token=(\S+)", capsys.readouterr().out).group(1)
    assert len(token) >= 32
    assert train.main(["elicit", "--db", str(tmp_path / "b.sqlite"), "--dry-run", "--pool-size", "5"]) == 2
    assert "smaller than --n-pairs" in capsys.readouterr().err
    assert train.main(["elicit", "--db", str(tmp_path / "c.sqlite"), "--dry-run", "--token", "short"]) == 2
    assert capsys.readouterr().err.startswith("error: --token")
    assert (
        train.main(["elicit", "--db", str(tmp_path / "c.sqlite"), "--dry-run", "--max-body-bytes", "10"]) == 2
    )
    assert capsys.readouterr().err.startswith("error: --max-body-bytes")
    assert not (tmp_path / "c.sqlite").exists()
    assert train.main(["elicit-export", "--db", str(tmp_path / "none.sqlite"), "--out", str(tmp_path)]) == 2
    assert "no such database" in capsys.readouterr().err


def test_pairs_from_a_dataset_file(tmp_path, capsys):
    states = np.array([[88, 89, 89, 89], [87, 86, 87, 88]])
    actions = np.array([[3, 0, 0], [2, 3, 3]])
    path = tmp_path / "pairs.npz"
    PreferenceDataset(
        Segments(states, actions), Segments(states[::-1], actions[::-1]), np.array([1.0, 0.0])
    ).save(path)
    db = tmp_path / "s.sqlite"
    assert train.main(["elicit", "--db", str(db), "--pairs", str(path), "--n-pairs", "2", "--dry-run"]) == 0
    assert count(db, "pairs") == 2
    assert (
        train.main(
            [
                "elicit",
                "--db",
                str(tmp_path / "x.sqlite"),
                "--pairs",
                str(path),
                "--n-pairs",
                "3",
                "--dry-run",
            ]
        )
        == 2
    )
    assert "more than the 2 pairs" in capsys.readouterr().err


def _threads(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/task"))


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="counts threads through /proc")
def test_the_command_serves_until_interrupted(tmp_path):
    """The real command (waitress): start it on a free port; 200 half-sent requests add no thread and a
    participant still gets through; the access log on stderr names no token; Ctrl-C stops it."""
    db = tmp_path / "s.sqlite"
    cmd = [
        sys.executable,
        str(REPO / "train.py"),
        "elicit",
        "--db",
        str(db),
        "--port",
        "0",
        "--pool-size",
        "40",
        "--n-pairs",
        "3",
        "--no-comprehension-check",
        "--condition",
        "regret",
        "--token",
        "k" * 20,
        "--threads",
        "3",
    ]
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    watchdog = threading.Timer(60, proc.kill)  # the test stops by itself even if the server hangs
    watchdog.start()
    try:
        link = None
        for _ in range(20):
            line = proc.stdout.readline()
            if not line:
                break
            m = re.match(r"participant link: (http://\S+)/", line)
            if m:
                link = m.group(1)
                break
        assert link, proc.stderr.read() if proc.poll() is not None else "no participant link printed"
        with urllib.request.urlopen(link + "/healthz", timeout=10) as r:
            assert "Server" not in r.headers
        threads = _threads(proc.pid)
        port = int(link.rsplit(":", 1)[1])
        hanging = [socket.create_connection(("127.0.0.1", port), timeout=10) for _ in range(200)]
        for s in hanging:
            s.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ")
        req = urllib.request.Request(
            link + "/api/participants",
            data=b"{}",
            method="POST",
            headers={"Content-Type": "application/json"},
        )
        with urllib.request.urlopen(req, timeout=10) as r:
            p = json.loads(r.read())
        assert _threads(proc.pid) <= threads
        for s in hanging:
            s.close()
        body = json.dumps({"participant": p["participant"], "pair": p["pairs"][0], "choice": "left"}).encode()
        req = urllib.request.Request(
            link + "/api/answers", data=body, method="POST", headers={"Content-Type": "application/json"}
        )
        with urllib.request.urlopen(req, timeout=10) as r:
            assert r.status == 201
        with urllib.request.urlopen(f"{link}/p/{p['participant']}/instructions", timeout=10) as r:
            assert r.status == 200
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            rc = proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            pytest.fail("the server did not stop on Ctrl-C")
        watchdog.cancel()
    assert rc == 0
    log = proc.stderr.read()
    assert '"POST /api/answers" 201' in log and '"GET /p/[redacted]/instructions" 200' in log
    assert p["participant"] not in log and "k" * 20 not in log
    assert count(db) == 1
    out = tmp_path / "out"
    assert train.main(["elicit-export", "--db", str(db), "--out", str(out)]) == 0
    assert PreferenceDataset.load(out / "regret.npz").labels.tolist() == [1.0]


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--host", "0.0.0.0"], "--host 0.0.0.0 listens on every interface: name the host names"),
        (["--threads", "0"], "--threads: expected a whole number >= 1, got 0"),
        (["--channel-timeout", "0"], "--channel-timeout: expected a whole number >= 1, got 0"),
        (["--connection-limit", "-1"], "--connection-limit: expected"),
        (["--port", "70000"], "--port: expected 0..65535"),
        (["--new-participants-per-minute", "-1"], "--new-participants-per-minute: expected"),
        (["--completion-url", "javascript:alert(1)"], "completion URL: expected an absolute https:// URL"),
        (["--completion-code", "two words"], "completion code: expected 1-64 letters"),
    ],
)
def test_bad_server_flags_are_one_error_line(tmp_path, capsys, flags, message):
    db = tmp_path / "s.sqlite"
    assert (
        train.main(["elicit", "--db", str(db), "--dry-run", "--pool-size", "50", "--n-pairs", "5", *flags])
        == 2
    )
    err = capsys.readouterr().err
    assert err.startswith(f"error: {message}") and err.count("\n") == 1, err
    assert not db.exists()


def test_exposed_hosts_print_the_allowed_name_and_warn(tmp_path, capsys):
    base = ["elicit", "--db", str(tmp_path / "s.sqlite"), "--dry-run", "--pool-size", "50", "--n-pairs", "5"]
    assert train.main([*base, "--host", "0.0.0.0", "--allowed-host", "study.example.org", "10.1.2.3"]) == 0
    out, err = capsys.readouterr()
    assert "participant link: http://study.example.org:8000/" in out
    assert "anyone who can reach this machine" in err
    assert train.main([*base, "--host", "0.0.0.0", "--allowed-host", "*"]) == 0
    assert "any Host header is accepted" in capsys.readouterr().err
