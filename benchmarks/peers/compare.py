#!/usr/bin/env python
"""Side-by-side table of our results.json and imitation's (``run_imitation.py``), as markdown.

Project venv::

    python benchmarks/peers/compare.py --peer /work/peers-out/imitation_CartPole-v1.json \\
        [--ours RUN/results.json] [--budgets 50 100 400] [--out docs-table.md]

Both files share issue 11's schema ``{"env", "queries", "methods": {name: {"true_return",
"true_return_std", "curve": [[queries_used, true_return], ...]}}}``; a method without a curve (issue
10's offline ``results.json``: ``{"env", "n_pairs", "methods": {name: {"true_return", ...}}}``) is one
point at ``n_pairs``. Optional per-method keys shown when present: ``wall_seconds`` and
``queries_to_90`` (one entry per seed, ``null`` where not reached). The return at budget B is the
curve's last point with ``queries_used ≤ B`` (``—`` when the curve starts later): what the loop had
achieved having asked at most B queries. Bad input: one line naming the file and the problem, exit 2.
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from oracle import project_io


@dataclass(frozen=True)
class Method:
    """One row of the table."""

    source: str
    name: str
    true_return: float
    true_return_std: float
    curve: tuple[tuple[int, float], ...]
    wall_seconds: float | None
    queries_to_90: tuple[int | None, ...] | None


@dataclass(frozen=True)
class Results:
    env: str
    queries: int
    methods: tuple[Method, ...]
    oracle_return: float | None


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{where}: expected a finite number, got {value!r}")
    return float(value)


def _count(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"{where}: expected a non-negative integer, got {value!r}")
    return value


def _curve(value: Any, where: str) -> tuple[tuple[int, float], ...]:
    if not isinstance(value, list) or not value:
        raise ValueError(f"{where}: expected a non-empty list of [queries_used, true_return]")
    points = []
    for i, point in enumerate(value):
        if not isinstance(point, list) or len(point) != 2:
            raise ValueError(f"{where}[{i}]: expected [queries_used, true_return], got {point!r}")
        points.append((_count(point[0], f"{where}[{i}][0]"), _number(point[1], f"{where}[{i}][1]")))
    if any(b[0] < a[0] for a, b in itertools.pairwise(points)):
        raise ValueError(f"{where}: queries_used must not decrease along the curve")
    return tuple(points)


def _method(source: str, name: str, entry: Any, n_default: int, where: str) -> Method:
    if not isinstance(entry, dict):
        raise ValueError(f"{where}: expected an object, got {type(entry).__name__}")
    true_return = _number(entry.get("true_return"), f"{where}.true_return")
    curve = _curve(entry["curve"], f"{where}.curve") if "curve" in entry else ((n_default, true_return),)
    wall = entry.get("wall_seconds")
    to90 = entry.get("queries_to_90")
    if to90 is not None:
        if not isinstance(to90, list):
            raise ValueError(f"{where}.queries_to_90: expected a list (one entry per seed)")
        to90 = tuple(
            None if q is None else _count(q, f"{where}.queries_to_90[{i}]") for i, q in enumerate(to90)
        )
    return Method(
        source,
        name,
        true_return,
        _number(entry.get("true_return_std", 0.0), f"{where}.true_return_std"),
        curve,
        None if wall is None else _number(wall, f"{where}.wall_seconds"),
        to90,
    )


def parse_results(data: Any, source: str, where: str) -> Results:
    """Validate one results file's content (already parsed JSON)."""
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected a JSON object, got {type(data).__name__}")
    env = data.get("env")
    if not isinstance(env, str) or not env:
        raise ValueError(f"{where}: 'env' must be a non-empty string, got {env!r}")
    if "queries" in data:
        queries = _count(data["queries"], f"{where}: 'queries'")
    elif "n_pairs" in data:
        queries = _count(data["n_pairs"], f"{where}: 'n_pairs'")
    else:
        raise ValueError(f"{where}: needs 'queries' (online results) or 'n_pairs' (offline results)")
    methods = data.get("methods")
    if not isinstance(methods, dict) or not methods:
        raise ValueError(f"{where}: 'methods' must be a non-empty object")
    oracle = data.get("oracle_return")
    return Results(
        env,
        queries,
        tuple(_method(source, n, e, queries, f"{where}: methods.{n}") for n, e in methods.items()),
        None if oracle is None else _number(oracle, f"{where}: oracle_return"),
    )


def load_results(path: str | Path, source: str) -> Results:
    return parse_results(project_io().read_json(path), source, str(path))


def value_at(curve: tuple[tuple[int, float], ...], budget: int) -> float | None:
    """The true return of the curve's last point with ``queries_used ≤ budget`` (``None`` if none)."""
    best = None
    for q, r in curve:
        if q <= budget:
            best = r
    return best


def _fmt(x: float | None) -> str:
    return "—" if x is None else f"{x:.1f}"


def _fmt_to90(to90: tuple[int | None, ...] | None) -> str:
    if to90 is None:
        return "—"
    reached = [q for q in to90 if q is not None]
    cells = ", ".join("—" if q is None else str(q) for q in to90)
    return f"{cells} ({len(reached)}/{len(to90)} seeds)"


def table(results: list[Results], budgets: list[int]) -> str:
    """The markdown table (one row per method of every file)."""
    envs = {r.env for r in results}
    if len(envs) != 1:
        raise ValueError(f"the files are for different envs: {sorted(envs)}; compare one env at a time")
    head = [
        "source",
        "method",
        *(f"return @ {b}" for b in budgets),
        "final ± std",
        "wall s",
        "queries to 90 %",
    ]
    lines = [f"| {' | '.join(head)} |", f"|{'|'.join('---' for _ in head)}|"]
    for res in results:
        for m in res.methods:
            cells = [
                m.source,
                f"`{m.name}`",
                *(_fmt(value_at(m.curve, b)) for b in budgets),
                f"{m.true_return:.1f} ± {m.true_return_std:.1f}",
                "—" if m.wall_seconds is None else f"{m.wall_seconds:.0f}",
                _fmt_to90(m.queries_to_90),
            ]
            lines.append(f"| {' | '.join(cells)} |")
    oracle = next((r.oracle_return for r in results if r.oracle_return is not None), None)
    note = (
        f"\n\n{results[0].env}; oracle return {_fmt(oracle)}."
        if oracle is not None
        else f"\n\n{results[0].env}."
    )
    return "\n".join(lines) + note + "\n"


def default_budgets(results: list[Results]) -> list[int]:
    return sorted({q for r in results for m in r.methods for q, _ in m.curve})


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--peer", type=Path, nargs="+", required=True, help="imitation results JSON file(s)")
    parser.add_argument("--ours", type=Path, nargs="*", default=[], help="our results.json file(s)")
    parser.add_argument("--budgets", type=int, nargs="+", default=None, help="query budgets (columns)")
    parser.add_argument("--out", type=Path, default=None, help="also write the markdown here (atomically)")
    args = parser.parse_args(argv)
    try:
        if args.budgets is not None and min(args.budgets) < 0:
            raise ValueError(f"--budgets: {args.budgets}; expected non-negative integers")
        results = [load_results(p, "ours") for p in args.ours] + [
            load_results(p, "imitation") for p in args.peer
        ]
        text = table(results, args.budgets or default_budgets(results))
    except ValueError as e:
        print(f"compare: {e}", file=sys.stderr)
        return 2
    if args.out is not None:
        with project_io().atomic_open(args.out, "w") as f:
            f.write(text)
    print(text, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
