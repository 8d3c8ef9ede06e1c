#!/usr/bin/env python
"""Time the full Fig.-7 sweep and report where the time goes (issue 5: < 15 min on 2 cores; issue 12: ≤ 5 min).

    python benchmarks/sweep.py                        # 100 MDPs × 6 sizes × 2 models × 2 label kinds, 2 workers
    python benchmarks/sweep.py --n-mdps 10 --sizes 300 100000
    python benchmarks/sweep.py --report-only --out runs/bench-sweep   # re-read a finished run

Runs ``train.py sweep`` in-process in a *fresh* run folder (``--out``, emptied first unless
``--resume``), measures its wall time, then reads every cell record (``cells/*.json``, each with the
cell's own compute time and its split into dataset / learning / evaluation) and prints per-cell costs
by (size, model), the share of each phase, the slowest cells, and the sum of cell times divided by
the number of workers — the wall time an idle machine with that many cores would need. Writes
``benchmark.json`` to the run folder.

The cells' compute times are single-threaded wall times inside the workers; on a machine shared with
other jobs they, and the total, are pessimistic.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import train  # noqa: E402
from rlhf.experiments.runner import load_finished_cells  # noqa: E402
from rlhf.io import write_json  # noqa: E402

TARGET_SECONDS = 5 * 60
"""Issue 12's target for the full sweep on 2 cores (issue 5 asked for 15 min)."""


def _cell_seconds(rec: dict) -> dict[str, float]:
    r = rec["result"]
    setup = float(r.get("setup_seconds", 0.0))
    return {
        "total": float(rec["seconds"]),
        "import": float(r.get("import_seconds", 0.0)),
        "MDP + evaluator": float(r.get("mdp_seconds", 0.0)),
        "dataset": float(r["dataset_seconds"]),
        "policy set": float(r.get("policy_set_seconds", 0.0)),
        "learner setup": setup,
        "training": float(r["learn_seconds"]) - setup,
        "evaluation": float(r["eval_seconds"]),
    }


def report(out: Path, wall: float | None, workers: int) -> dict:
    records = list(load_finished_cells(out).values())
    if not records:
        raise SystemExit(f"no cell records in {out / 'cells'}")
    by_group: dict[tuple[int, str], list[dict[str, float]]] = {}
    for rec in records:
        c = rec["cell"]
        by_group.setdefault((c["size"], c["model"]), []).append(_cell_seconds(rec))
    total = sum(s["total"] for g in by_group.values() for s in g)
    with_cpu = [r for r in records if "cpu_seconds" in r]
    cpu_total = sum(r["cpu_seconds"] for r in with_cpu)
    wall_of_cpu_cells = sum(r["seconds"] for r in with_cpu)
    phases = {k: sum(s[k] for g in by_group.values() for s in g) for k in next(iter(by_group.values()))[0]}
    rows = []
    print(f"\n{len(records)} cells in {out}")
    print(
        f"{'size':>8} {'model':<15}{'cells':>6}{'mean s':>9}{'median':>9}{'max':>9}{'sum s':>9}{'share':>8}"
        f"{'train':>8}{'Π+setup':>8}{'data':>7}{'eval':>7}"
    )
    for (size, model), cells in sorted(by_group.items()):
        tot = [s["total"] for s in cells]
        row = {
            "size": size,
            "model": model,
            "cells": len(cells),
            "mean_s": statistics.fmean(tot),
            "median_s": statistics.median(tot),
            "max_s": max(tot),
            "sum_s": sum(tot),
            "share": sum(tot) / total,
            **{f"{k}_s": sum(s[k] for s in cells) for k in phases if k != "total"},
        }
        rows.append(row)
        print(
            f"{size:>8} {model:<15}{len(cells):>6}{row['mean_s']:>9.3f}{row['median_s']:>9.3f}{row['max_s']:>9.2f}"
            f"{row['sum_s']:>9.1f}{100 * row['share']:>7.1f}%{row['training_s']:>8.1f}"
            f"{row['policy set_s'] + row['learner setup_s']:>8.1f}{row['dataset_s']:>7.1f}{row['evaluation_s']:>7.1f}"
        )
    print(
        "\nwhere the time goes (sum over cells): "
        + ", ".join(f"{k} {v:.0f} s ({100 * v / total:.0f} %)" for k, v in phases.items() if k != "total")
    )
    slowest = sorted(records, key=lambda r: -r["seconds"])[:5]
    print(
        "slowest cells: "
        + "; ".join(
            f"{r['cell']['mdp']['name']} N={r['cell']['size']} {r['cell']['model']} {r['cell']['labels']} "
            f"{r['seconds']:.1f} s"
            for r in slowest
        )
    )
    ideal = total / workers
    if with_cpu:
        cpu_est = cpu_total / wall_of_cpu_cells * total  # all cells, at the measured CPU/wall ratio
        print(
            f"CPU time of the {len(with_cpu)} cells that recorded it: {cpu_total:.0f} s "
            f"({100 * cpu_total / wall_of_cpu_cells:.0f} % of their wall time: the rest is waiting for a "
            f"core on a shared machine) → all cells ≈ {cpu_est:.0f} CPU s → {cpu_est / workers / 60:.1f} min "
            f"on {workers} idle cores"
        )
    else:
        cpu_est = None
    print(
        f"\nsum of cell times {total:.0f} s → {ideal / 60:.1f} min on {workers} idle cores "
        f"(target {TARGET_SECONDS / 60:.0f} min: {'met' if ideal < TARGET_SECONDS else 'NOT met'})"
    )
    if wall is not None:
        print(
            f"measured wall time of the sweep: {wall:.0f} s = {wall / 60:.1f} min with {workers} workers "
            f"(target {'met' if wall < TARGET_SECONDS else 'NOT met'}); load average now "
            f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs"
        )
    return {
        "n_cells": len(records),
        "workers": workers,
        "wall_seconds": wall,
        "sum_cell_seconds": total,
        "ideal_wall_seconds": ideal,
        "cpu_seconds_recorded": cpu_total,
        "n_cells_with_cpu": len(with_cpu),
        "estimated_cpu_seconds_all_cells": cpu_est,
        "target_seconds": TARGET_SECONDS,
        "phases_seconds": phases,
        "by_size_and_model": rows,
        "slowest": [{"cell": r["cell"], "seconds": r["seconds"]} for r in slowest],
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(),
            "load_average_at_end": os.getloadavg(),
        },
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "bench-sweep")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--n-mdps", type=int, default=100)
    p.add_argument("--sizes", type=int, nargs="+", default=None)
    p.add_argument("--backend", default="process", choices=["process", "serial", "ray"])
    p.add_argument("--resume", action="store_true", help="keep finished cells in --out (time only the rest)")
    p.add_argument("--report-only", action="store_true", help="only summarise the cell records in --out")
    args = p.parse_args()

    wall = None
    if not args.report_only:
        if args.out.exists() and not args.resume:
            shutil.rmtree(args.out)
        argv = [
            "sweep",
            "--n-mdps",
            str(args.n_mdps),
            "--out",
            str(args.out),
            "--workers",
            str(args.workers),
            "--backend",
            args.backend,
        ]
        if args.sizes:
            argv += ["--sizes", *map(str, args.sizes)]
        t0 = time.perf_counter()
        code = train.main(argv)
        wall = time.perf_counter() - t0
        if code:
            return code
    result = report(args.out, wall, args.workers)
    write_json(args.out / "benchmark.json", result)
    print(f"wrote {args.out / 'benchmark.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
