"""Time to refuse hostile JSON request bodies: :func:`rlhf.io.loads_json` on the body's bytes (what the
elicitation server runs on every JSON body) on bodies of ``--sizes`` bytes.

    python benchmarks/json_depth.py                      # this checkout
    python benchmarks/json_depth.py --code ../main       # and another checkout, alternating

The bodies: ``"`` followed by escaped quotes (``\\"\\"\\"…``, never closed), ``"\\`` repeated, and a
valid document of many short strings. Each (checkout, size) is timed in a fresh process, the
checkouts alternating, ``--repeat`` times; the best time of each is printed. Write the machine's load
(``uptime``) beside the numbers.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = """
import sys, time
sys.path.insert(0, sys.argv[1])
from rlhf.io import loads_json
kind, n = sys.argv[2], int(sys.argv[3])
unit = {"escaped-quotes": b'\\\\"', "quote-backslash": b'"\\\\', "strings": b'"ab", '}[kind]
body = (b'"' if kind == "escaped-quotes" else b"[" if kind == "strings" else b"") + unit * (n // len(unit))
if kind == "strings":
    body = body[:-2] + b"]"
t0 = time.perf_counter()
try:
    loads_json(body, "the body", max_chars=len(body), max_depth=64)
    outcome = "parsed"
except ValueError as e:
    outcome = str(e)[:60]
print(f"{time.perf_counter() - t0:.4f} {outcome}")
"""

KINDS = ("escaped-quotes", "quote-backslash", "strings")


def run(code: Path, kind: str, size: int) -> tuple[float, str]:
    out = subprocess.run(
        [sys.executable, "-c", CHILD, str(code), kind, str(size)],
        capture_output=True,
        text=True,
        check=True,
        timeout=3600,
    ).stdout.split(maxsplit=1)
    return float(out[0]), out[1].strip()


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--code", type=Path, action="append", default=[], help="another checkout to time")
    parser.add_argument("--sizes", type=int, nargs="+", default=[4096, 16384])
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    codes = [ROOT, *(c.resolve() for c in args.code)]
    rows = []
    for kind in KINDS:
        for size in args.sizes:
            best: dict[Path, float] = {}
            outcome: dict[Path, str] = {}
            for _ in range(args.repeat):
                for code in codes:  # alternating
                    t, outcome[code] = run(code, kind, size)
                    best[code] = min(best.get(code, t), t)
            rows.append({"kind": kind, "bytes": size, **{str(c): best[c] for c in codes}})
            cells = "  ".join(f"{c.name}: {best[c] * 1e3:9.1f} ms ({outcome[c][:40]})" for c in codes)
            print(f"{kind:16} {size:>8} B  {cells}", flush=True)
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
