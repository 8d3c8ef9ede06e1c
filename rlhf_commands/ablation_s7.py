"""``python train.py ablation-s7``: which difference between the authors' protocol and ours flips which
result of thesis §7 (Fig. 9: greedy Â* with vs without absorbing transitions; Fig. 10: Q-learning AAC
with r, A*_r and Â*_r as the reward).

Each step of :data:`rlhf.experiments.ablation_s7.ABLATION_STEPS` is the authors' protocol with one
difference switched to ours (the last step is our protocol). Outputs in ``--out``: ``cells/``
(resumable; steps share the cells their difference does not touch), ``config.json``,
``results.json`` (per step: the Fig.-9 groups and the Fig.-10 summary), ``ablation.md`` (the table)
and ``summary.txt``.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Literal, Mapping

from rlhf.experiments.ablation_s7 import (
    ABLATION_STEPS,
    LEARNER_GRID,
    fig9_cells,
    fig10_cells,
    run_fig9_cell,
    run_fig10_cell,
    run_table_cell,
    summarize_fig9,
    summarize_fig10,
    summarize_validation,
    table_cell,
    validation_cells,
    with_table,
)
from rlhf.experiments.domain import build_mdp, evaluator_for
from rlhf.experiments.runner import cell_key, run_cells, run_folder
from rlhf.io import atomic_open, write_json
from rlhf_commands._mdps import DELIVERY, folder_specs, generator_specs

STEP_NAMES: tuple[str, ...] = tuple(s.name for s in ABLATION_STEPS)
QUICK = {"n_mdps": 3, "sizes": (300,), "n_steps": 100, "budget_scale": 0.05, "pairs_scale": 0.01}


@dataclass
class Args:
    """Ablation of thesis §7: from the authors' protocol, switch one difference at a time to ours and
    recompute Fig. 9 (near-optimal fractions, Wilcoxon) and Fig. 10 (AAC, Wilcoxon)."""

    n_mdps: int | None = None
    """Generated random MDPs for Fig. 9 (board seeds --seed …; default 20, 3 with --quick)."""
    fig10_n_mdps: int | None = None
    """MDPs for Fig. 10 (the first of Fig. 9's; default the same number)."""
    seed: int = 0
    """First board seed and the seed of every dataset, learner and Q-learning run."""
    mdps: Path | None = None
    """Folder of MDP JSON files (e.g. ../shared/data/reference_mdps) instead of generated boards."""
    mdp_limit: int | None = None
    """Use only the first N MDPs of --mdps."""
    sizes: tuple[int, ...] | None = None
    """Fig. 9 dataset sizes (default 10000; 300 with --quick)."""
    labels: tuple[Literal["noiseless", "stochastic"], ...] = ("noiseless",)
    """Fig. 9 label kinds."""
    steps: tuple[str, ...] = STEP_NAMES
    """Ablation steps to run (default all)."""
    figures: tuple[Literal["fig9", "fig10"], ...] = ("fig9", "fig10")
    """Which figures to recompute."""
    n_steps: int | None = None
    """Override the Â* learner's step count (default: each protocol's 1000; 100 with --quick)."""
    budget_scale: float | None = None
    """Scale of the Q-learning budget (default 1; 0.05 with --quick)."""
    pairs_scale: float | None = None
    """Scale of Fig. 10's Â* dataset (default 1: 100 000 / 10 000 pairs; 0.01 with --quick)."""
    gamma: float = 0.999
    """Discount of the labels, planning, Q-learning and evaluation."""
    out: Path | None = None
    """Run folder (default runs/ablation-s7, or runs/ablation-s7-quick). Reruns resume."""
    backend: Literal["process", "serial", "ray"] = "process"
    """Where cells run."""
    workers: int | None = None
    """Parallel workers (default: all CPUs)."""
    quick: bool = False
    """A small version for tests: 3 MDPs, 300 pairs, 100 learner steps, 5 % of the Q budget."""
    progress: bool = True
    """Show a progress bar."""
    learner_grid: tuple[str, ...] = tuple(LEARNER_GRID)
    """With --validate-learner: the grid entries to run (the first is the reference of the tests)."""
    validate_learner: bool = False
    """Instead of the ablation: run our protocol's Fig.-9 "with" cells over the Â* learner grid
    (learning rate × steps × best-loss/last iterate) on the MDPs given (use seeds disjoint from every
    reported experiment, e.g. --seed 10000 --n-mdps 30) and write validation.json / validation.md."""


def pick(value: Any, quick: bool, *, default: Any, quick_default: Any) -> Any:
    """A flag's value, else its --quick default, else its default."""
    return value if value is not None else (quick_default if quick else default)


def mdp_specs(n_mdps: int, seed: int, mdps: Path | None, limit: int | None) -> list[dict[str, Any]]:
    return folder_specs(mdps, limit) if mdps is not None else generator_specs(n_mdps, seed)


def fmt_p(p: float) -> str:
    return f"{p:.2g}" if p >= 1e-3 else f"{p:.1e}"


def write_text(path: Path, text: str) -> None:
    with atomic_open(path, "w") as f:
        f.write(text)


def run_cell(cell: Mapping[str, Any]) -> dict[str, Any]:
    """One Fig.-9 or Fig.-10 cell on its MDP (built here; the science is in rlhf.experiments.ablation_s7)."""
    mdp = build_mdp(DELIVERY, cell["mdp"])
    evaluator = evaluator_for(DELIVERY, cell["mdp"], float(cell["gamma"]))
    if cell["experiment"] == "ablation-s7-table":
        return run_table_cell(mdp, cell)
    if cell["experiment"] == "ablation-s7-fig9":
        return run_fig9_cell(mdp, evaluator, cell)
    return run_fig10_cell(mdp, evaluator, cell)


def _resolve(args: Args) -> tuple[dict[str, Any], list[tuple[Any, list[dict], list[dict]]]]:
    q = args.quick
    n_mdps = pick(args.n_mdps, q, default=20, quick_default=QUICK["n_mdps"])
    sizes = pick(args.sizes, q, default=(10_000,), quick_default=QUICK["sizes"])
    n_steps = pick(args.n_steps, q, default=None, quick_default=QUICK["n_steps"])
    budget_scale = pick(args.budget_scale, q, default=1.0, quick_default=QUICK["budget_scale"])
    pairs_scale = pick(args.pairs_scale, q, default=1.0, quick_default=QUICK["pairs_scale"])
    bad = [s for s in args.steps if s not in STEP_NAMES]
    if bad or not args.steps:
        raise ValueError(f"--steps: expected names among {', '.join(STEP_NAMES)}, got {list(args.steps)}")
    if n_mdps < 1 or not sizes or min(sizes) < 1 or (n_steps is not None and n_steps < 1):
        raise ValueError(
            f"--n-mdps / --sizes / --n-steps: expected positive numbers, got {n_mdps}, {sizes}, {n_steps}"
        )
    if not (0 < budget_scale <= 1 and 0 < pairs_scale <= 1):
        raise ValueError(
            f"--budget-scale / --pairs-scale: expected values in (0, 1], got {budget_scale}, {pairs_scale}"
        )
    if not 0.0 < args.gamma < 1.0:
        raise ValueError(f"--gamma: expected a discount in (0, 1), got {args.gamma}")
    limit = (
        args.mdp_limit if args.mdp_limit is not None else (n_mdps if args.mdps is not None and q else None)
    )
    specs = mdp_specs(n_mdps, args.seed, args.mdps, limit)
    n10 = len(specs) if args.fig10_n_mdps is None else min(len(specs), max(1, args.fig10_n_mdps))
    plan = []
    for step in ABLATION_STEPS:
        if step.name not in args.steps:
            continue
        c9 = (
            fig9_cells(step, specs, sizes, args.labels, seed=args.seed, gamma=args.gamma, n_steps=n_steps)
            if "fig9" in args.figures
            else []
        )
        c10 = (
            fig10_cells(
                step,
                specs[:n10],
                seed=args.seed,
                gamma=args.gamma,
                n_steps=n_steps,
                budget_scale=budget_scale,
                pairs_scale=pairs_scale,
            )
            if "fig10" in args.figures
            else []
        )
        plan.append((step, c9, c10))
    config = {
        "experiment": "ablation-s7",
        **{k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(args).items()},
        "resolved": {
            "n_mdps": len(specs),
            "fig10_n_mdps": n10,
            "sizes": list(sizes),
            "n_steps": n_steps,
            "budget_scale": budget_scale,
            "pairs_scale": pairs_scale,
        },
        "mdps_used": [s["name"] for s in specs],
    }
    return config, plan


def _table(rows: list[dict[str, Any]]) -> str:
    head = (
        "| step | change | pairs | greedy Â* near-opt w / wo | w / wo better | p | Â* as reward near-opt w / wo | p "
        "| per-state mean \\|max Â*\\| w / wo, p | AAC r / A* / Â* | r−Â* (>/<, p) | A*−Â* (>/<, p) | ordering (slowest first) |"
    )
    lines = [head, "|" + "---|" * 13]
    for row in rows:
        f9, f10 = row.get("fig9") or [None], row.get("fig10")
        for g in f9:
            cols = [row["step"], row["description"]]
            if g is None:
                cols += ["–"] * 7
            else:
                ga, ar, mx = g["greedy_advantage"], g["advantage_as_reward"], g["max_abs_per_state"]
                cols += [
                    f"{g['size']} {g['labels']}",
                    f"{ga['near_optimal_with']:.2f} / {ga['near_optimal_without']:.2f}",
                    f"{ga['with_better']} / {ga['without_better']}",
                    fmt_p(ga["p"]),
                    f"{ar['near_optimal_with']:.2f} / {ar['near_optimal_without']:.2f}",
                    fmt_p(ar["p"]),
                    f"{mx['mean_with']:.2f} / {mx['mean_without']:.2f}, {fmt_p(mx['p'])}",
                ]
            if f10 is None:
                cols += ["–"] * 4
            else:
                m, t = f10["aac_mean"], f10["tests"]
                ra, aa = t["true_reward-learned_advantage"], t["optimal_advantage-learned_advantage"]
                cols += [
                    f"{m['true_reward']:.3f} / {m['optimal_advantage']:.3f} / {m['learned_advantage']:.3f}",
                    f"{ra['first_larger']}/{ra['first_smaller']}, {fmt_p(ra['p'])}",
                    f"{aa['first_larger']}/{aa['first_smaller']}, {fmt_p(aa['p'])}",
                    f10["ordering_slowest_first"]
                    .replace("true_reward", "r")
                    .replace("optimal_advantage", "A*")
                    .replace("learned_advantage", "Â*"),
                ]
            lines.append("| " + " | ".join(cols) + " |")
    return "\n".join(lines) + "\n"


def _unique(cells: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return list({cell_key(c): c for c in cells}.values())


def _run(args: Args, cells: list[dict[str, Any]], out: Path, desc: str) -> list[dict[str, Any]]:
    if not cells:
        return []
    return run_cells(
        cells, run_cell, out, backend=args.backend, n_workers=args.workers, progress=args.progress, desc=desc
    )


def _validate(args: Args, config: dict[str, Any]) -> int:
    out = args.out or Path("runs/advantage-validation")
    specs_n = config["resolved"]["n_mdps"]
    specs = mdp_specs(specs_n, args.seed, args.mdps, args.mdp_limit)
    sizes = config["resolved"]["sizes"]
    bad = [g for g in args.learner_grid if g not in LEARNER_GRID]
    if bad or not args.learner_grid:
        raise ValueError(f"--learner-grid: expected names among {', '.join(LEARNER_GRID)}, got {bad or []}")
    grid = {k: LEARNER_GRID[k] for k in args.learner_grid}
    if args.quick:
        grid = {k: replace(v, n_steps=min(v.n_steps, 100)) for k, v in grid.items() if v.n_steps == 1000}
    per = validation_cells(specs, sizes, args.labels, grid, seed=args.seed, gamma=args.gamma)
    reference = next(iter(per))
    with run_folder(out, "advantage-validation") as folder:
        folder.write_config({**config, "experiment": "advantage-validation", "grid": list(per)})
        cells = _unique([c for cs in per.values() for c in cs])
        by_key = dict(zip(map(cell_key, cells), _run(args, cells, out, "validation")))
        summary = summarize_validation(
            {k: [by_key[cell_key(c)] for c in cs] for k, cs in per.items()}, reference
        )
        lines = [
            f"| learner | greedy Â* near-opt | vs {reference} (better/worse, p) | Â* as reward near-opt "
            "| vs ref (better/worse, p) | mean \\|max Â*\\| | mean final loss |",
            "|---|---|---|---|---|---|---|",
        ]
        for name, e in summary.items():
            g, a = e["greedy_advantage"], e["advantage_as_reward"]
            lines.append(
                f"| {name} | {g['near_optimal']:.2f} | {g['vs_reference_better']}/{g['vs_reference_worse']}, "
                f"{fmt_p(g['p'])} | {a['near_optimal']:.2f} | {a['vs_reference_better']}/{a['vs_reference_worse']}, "
                f"{fmt_p(a['p'])} | {e['mean_abs_max']:.2f} | {e['mean_final_loss']:.4f} |"
            )
        table = "\n".join(lines) + "\n"
        write_json(out / "validation.json", {"experiment": "advantage-validation", "grid": summary})
        write_text(out / "validation.md", table)
    print(table, end="")
    return 0


def run(args: Args) -> int:
    config, plan = _resolve(args)
    if args.validate_learner:
        return _validate(args, config)
    out = args.out or Path("runs/ablation-s7-quick" if args.quick else "runs/ablation-s7")
    with run_folder(out, "ablation-s7") as folder:
        folder.write_config(config)
        t0 = time.perf_counter()
        # Phase 1: the Â* tables of Fig. 10 (shared by steps that change only Q-learning settings).
        tables = _unique([t for _, _, c10 in plan for t in map(table_cell, c10) if t is not None])
        learned = dict(zip(map(cell_key, tables), _run(args, tables, out, "ablation-s7 Â* tables")))
        for i, (step, c9, c10) in enumerate(plan):
            c10 = [with_table(c, learned[cell_key(t)]) if (t := table_cell(c)) else c for c in c10]
            plan[i] = (step, c9, c10)
        # Phase 2: the Fig.-9 cells and the Q-learning runs.
        cells = _unique([c for _, c9, c10 in plan for c in (*c9, *c10)])
        results = _run(args, cells, out, "ablation-s7")
        seconds = time.perf_counter() - t0
        by_key = {cell_key(c): r for c, r in zip(cells, results)}
        rows = []
        for step, c9, c10 in plan:
            r9 = [by_key[cell_key(c)] for c in c9]
            r10 = [by_key[cell_key(c)] for c in c10]
            rows.append(
                {
                    "step": step.name,
                    "description": step.description,
                    "affects": list(step.figures),
                    "fig9": summarize_fig9(step, c9, r9) if c9 else None,
                    "fig10": summarize_fig10(c10, r10) if c10 else None,
                }
            )
        table = _table(rows)
        write_json(
            out / "results.json", {"experiment": "ablation-s7", "wall_seconds": seconds, "steps": rows}
        )
        write_text(out / "ablation.md", table)
        text = (
            f"ablation-s7: {len(tables)} Â* tables, {len(cells)} distinct cells, {seconds:.1f} s\n\n{table}"
        )
        write_text(out / "summary.txt", text)
    print(text, end="")
    print(f"wrote {out / 'results.json'}, {out / 'ablation.md'}")
    return 0
