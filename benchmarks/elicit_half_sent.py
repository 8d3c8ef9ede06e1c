#!/usr/bin/env python
"""Half-sent requests against the real ``train.py elicit`` (waitress): threads, memory, and how long a
normal request then waits.

    python benchmarks/elicit_half_sent.py                       # 900 and 2000 connections, defaults
    python benchmarks/elicit_half_sent.py --n 5000 --server-flags "--connection-limit 10000"

For each N: start the command on a free loopback port, count its threads (``/proc/PID/task``) and
resident memory, open N connections that each send half a request line and then nothing, count
again, and time one normal ``GET /healthz``. Loopback only; every socket is closed and the server
stopped (Ctrl-C) at the end. Linux only (``/proc``). Write the machine's load (``uptime``) beside the
numbers: the timings depend on it.
"""

from __future__ import annotations

import argparse
import re
import shlex
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS"):
            return int(line.split()[1])
    return -1


def run(n: int, server_flags: list[str]) -> str:
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, str(REPO / "train.py"), "elicit", "--db", f"{tmp}/s.sqlite", "--port", "0"]
        cmd += ["--pool-size", "50", "--n-pairs", "5", "--no-access-log", *server_flags]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        socks: list[socket.socket] = []
        try:
            base = None
            for _ in range(20):
                m = re.match(r"participant link: (http://\S+)/", proc.stdout.readline())  # type: ignore[union-attr]
                if m:
                    base = m.group(1).replace("localhost", "127.0.0.1")
                    break
            assert base, "the server printed no link"
            port = int(base.rsplit(":", 1)[1])
            urllib.request.urlopen(base + "/healthz", timeout=10).read()
            threads0, rss0 = len(list(Path(f"/proc/{proc.pid}/task").iterdir())), _rss_kb(proc.pid)
            for _ in range(n):
                s = socket.socket()
                s.settimeout(5)
                try:
                    s.connect(("127.0.0.1", port))
                    s.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ")
                except OSError:
                    s.close()
                    break  # the listen backlog is full
                socks.append(s)
            time.sleep(1)
            threads1, rss1 = len(list(Path(f"/proc/{proc.pid}/task").iterdir())), _rss_kb(proc.pid)
            t0 = time.monotonic()
            urllib.request.urlopen(base + "/healthz", timeout=300).read()
            waited = time.monotonic() - t0
        finally:
            for s in socks:
                s.close()
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=30)
    return (
        f"{len(socks):>5} half-sent  threads {threads0} -> {threads1}  RSS {rss0 // 1024} -> {rss1 // 1024} MB"
        f"  normal request answered after {waited:.1f} s"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, nargs="+", default=[900, 2000], help="connections to open")
    parser.add_argument("--server-flags", default="", help="extra train.py elicit flags, one string")
    args = parser.parse_args()
    for n in args.n:
        print(run(n, shlex.split(args.server_flags)), flush=True)


if __name__ == "__main__":
    main()
