"""``python train.py human``: learning r̂ from partitions of real human preferences (thesis Figs. 6, 12).

For every UI condition in ``--data`` (the published human format), every number of partitions k
(1, 2, 5, 10, 20) and seed (0–9): the condition's pairs are shuffled with the seed and cut into k
partitions of ⌊n/k⌋ pairs (REFERENCE A4: n = the smallest condition's size, so every condition
learns from equally many pairs; ``--partition-base own`` uses each condition's own size). Each
preference model (partial return, regret) learns r̂ = φᵀw over the 6 reward features from each
partition; the max-entropy optimal policy of r̂ is scored by its scaled return on the delivery task
under the true reward (near-optimal = > 0.9).

Fig. 6 is the NO-STATS-UI condition (``Privileged-Control``); Fig. 12 compares the three UI
conditions. Outputs in ``--out``: ``cells/`` (resumable), ``config.json``, ``results.json`` (per
(condition, k, model): fraction near-optimal, mean / clipped-mean scaled return; per (condition, k):
paired Wilcoxon regret vs partial return over the seed × partition runs), ``fig6.png``,
``fig12.png`` and ``summary.txt``.
"""

from __future__ import annotations

import functools
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

from rlhf.experiments.human_partitions import (
    THESIS_NAMES,
    HumanSettings,
    condition_dataset,
    human_cells,
    order_conditions,
    partition_indices,
    run_human_cell,
    summarize_human,
)
from rlhf.experiments.runner import run_folder
from rlhf.experiments.stats import NEAR_OPTIMAL_THRESHOLD
from rlhf.io import write_json
from rlhf.plotting import legend_outside, pyplot, save_figure
from rlhf_commands._flags import (
    RunFlags,
    code_version,
    default_out,
    flag_errors,
    pick,
    run_experiment_cells,
    write_text,
)
from rlhf_commands._mdps import DELIVERY, HUMAN_DATA
from rlhf_commands.sweep import MODEL_STYLE

__all__ = ["Args", "partition_indices", "run"]

FIG6_CONDITION = "Privileged-Control"
DEFAULT_PARTITIONS: tuple[int, ...] = (1, 2, 5, 10, 20)
QUICK_PARTITIONS: tuple[int, ...] = (1, 2)
DEFAULT_SEEDS: tuple[int, ...] = tuple(range(10))
HUMAN_CELL = functools.partial(run_human_cell, domain=DELIVERY)
"""The human-partition cell function on the delivery domain (picklable, for the runner's workers)."""


@dataclass
class _HumanFlags:
    data: Path = HUMAN_DATA
    """Folder with <C>_full_filtered_segment_pairs.npy and <C>_full_filtered_Y.npy per condition."""
    conditions: tuple[str, ...] = ()
    """Conditions to use (default: every condition found in --data)."""
    partitions: tuple[int, ...] | None = None
    """Numbers of partitions k; each run learns from ⌊n/k⌋ pairs (default 1 2 5 10 20; 1 2 with --quick)."""
    seeds: tuple[int, ...] | None = None
    """Shuffle seeds (default 0 … 9; 0 with --quick)."""
    partition_base: Literal["min", "own"] = "min"
    """n in ⌊n/k⌋: the smallest condition's size (the reference, equal data per condition) or each
    condition's own size."""
    models: tuple[Literal["partial_return", "regret"], ...] = ("partial_return", "regret")
    """Preference models that learn r̂."""
    method: Literal["successor_features", "exact"] = "successor_features"
    """How the regret model gets V*/Q* of r̂ (successor features over Π as in the thesis, or exact)."""


@dataclass
class Args(RunFlags, _HumanFlags):
    """Figs. 6 and 12: learn r̂ with partial return and regret from partitions of each human condition;
    fraction near-optimal and scaled return on the delivery task, Wilcoxon per condition."""

    gamma: float = 0.999
    """Discount of the regret model's values and of the evaluation."""
    out: Path | None = None
    """Run folder (default runs/human, or runs/human-quick with --quick). Reruns resume."""
    quick: bool = False
    """A small version for tests and CI: partitions 1 and 2, seed 0 (flags given explicitly win)."""


def _resolve(args: Args) -> tuple[list[str], dict[str, int], tuple[int, ...], tuple[int, ...], Path]:
    from rlhf.human import find_human_conditions

    found = find_human_conditions(args.data)
    if not found:
        raise ValueError(
            f"--data: no human conditions (<C>_full_filtered_segment_pairs.npy + _Y.npy) in {args.data}"
        )
    conditions = list(args.conditions) or order_conditions(found)
    missing = [c for c in conditions if c not in found]
    if missing:
        raise ValueError(f"--conditions: {', '.join(missing)} not in {args.data} (found: {', '.join(found)})")
    settings = _settings(args)
    data = str(Path(args.data).resolve())
    sizes = {c: len(condition_dataset(DELIVERY, data, c)) for c in conditions}
    return conditions, sizes, settings.partitions, settings.seeds, default_out(args, "human")


def _settings(args: Args) -> HumanSettings:
    partitions = pick(args.partitions, args.quick, default=DEFAULT_PARTITIONS, quick_default=QUICK_PARTITIONS)
    seeds = pick(args.seeds, args.quick, default=DEFAULT_SEEDS, quick_default=(0,))
    with flag_errors(args):
        return HumanSettings(
            partitions=tuple(partitions),
            seeds=tuple(seeds),
            partition_base=args.partition_base,
            models=tuple(args.models),
            method=args.method,
            gamma=args.gamma,
        )


def make_cells(
    args: Args,
    conditions: list[str],
    sizes: dict[str, int],
    partitions: tuple[int, ...],
    seeds: tuple[int, ...],
) -> list[dict[str, Any]]:
    """Every (seed, condition, k, partition, model) cell (:func:`rlhf.experiments.human_partitions.human_cells`)."""
    from dataclasses import replace

    settings = replace(_settings(args), partitions=partitions, seeds=seeds)
    with flag_errors(args):
        return human_cells(settings, str(Path(args.data).resolve()), {c: sizes[c] for c in conditions})


# --------------------------------------------------------------------------- the report


def _group(summary: dict[str, Any], cond: str, k: int, model: str) -> dict[str, Any]:
    return next(
        g for g in summary["groups"] if (g["condition"], g["partitions"], g["model"]) == (cond, k, model)
    )


def plot_conditions(summary: dict[str, Any], conditions: list[str], path: Path, title: str) -> None:
    """Fraction near-optimal (top) and clipped mean scaled return (bottom) vs partition size, one
    column per condition; ``*`` marks p < 0.05 (Wilcoxon, regret vs partial return)."""
    plt = pyplot()

    parts = summary["partitions"]
    fig, axes = plt.subplots(2, len(conditions), figsize=(4.6 * len(conditions) + 0.6, 7.0), squeeze=False)
    for j, cond in enumerate(conditions):
        sizes = [_group(summary, cond, k, summary["models"][0])["partition_size"] for k in parts]
        for i, (metric, ylabel) in enumerate(
            (
                ("fraction_near_optimal", f"fraction near-optimal (> {NEAR_OPTIMAL_THRESHOLD:g})"),
                ("clipped_mean", "mean scaled return (clipped to [−1, 1])"),
            )
        ):
            ax = axes[i][j]
            for model in summary["models"]:
                ax.plot(
                    sizes,
                    [_group(summary, cond, k, model)[metric] for k in parts],
                    **MODEL_STYLE[model],
                    linewidth=1.8,
                )
            for t in summary["wilcoxon"]:
                if t["condition"] == cond and t["wilcoxon"]["significant"]:
                    top = max(_group(summary, cond, t["partitions"], m)[metric] for m in summary["models"])
                    ax.annotate(
                        "*",
                        (t["partition_size"], top),
                        textcoords="offset points",
                        xytext=(0, 4),
                        ha="center",
                        fontsize=14,
                    )
            ax.set_xscale("log")
            ax.set_xticks(sizes, [f"{s}\n(k={k})" for s, k in zip(sizes, parts)])
            ax.minorticks_off()
            ax.set_ylim(-1.05 if metric == "clipped_mean" else -0.02, 1.08)
            ax.grid(True, alpha=0.3)
            if i == 0:
                ax.set_title(f"{THESIS_NAMES.get(cond, cond)} ({cond})")
            else:
                ax.set_xlabel("pairs per partition")
            if j == 0:
                ax.set_ylabel(ylabel)
    legend_outside(axes[0][-1], fontsize=9)
    fig.suptitle(title)
    save_figure(fig, path, dpi=110)


def format_summary(summary: dict[str, Any], header: str) -> str:
    lines = [
        header,
        "",
        f"{'condition':<20}{'k':>4}{'pairs':>7}  {'model':<15}{'runs':>5}{'near-opt':>10}"
        f"{'mean':>9}{'clipped':>9}{'median':>9}",
    ]
    for g in summary["groups"]:
        lines.append(
            f"{g['condition']:<20}{g['partitions']:>4}{g['partition_size']:>7}  {g['model']:<15}{g['n']:>5}"
            f"{g['fraction_near_optimal']:>10.3f}{g['mean']:>9.3f}{g['clipped_mean']:>9.3f}{g['median']:>9.3f}"
        )
    if summary["wilcoxon"]:
        lines += [
            "",
            "Wilcoxon signed-rank, regret vs partial return (paired by seed × partition, two-sided):",
        ]
        for t in summary["wilcoxon"]:
            w = t["wilcoxon"]
            lines.append(
                f"  {t['condition']:<20}k={t['partitions']:<3} p = {w['pvalue']:.3g}  (mean diff "
                f"{w['mean_difference']:+.3f}; regret better {w['n_x_better']}, partial return better "
                f"{w['n_y_better']}, ties {w['n'] - w['n_nonzero']})  near-opt "
                f"{t['regret_fraction_near_optimal']:.2f} vs {t['partial_return_fraction_near_optimal']:.2f}"
            )
    return "\n".join(lines) + "\n"


def run(args: Args) -> int:
    conditions, sizes, partitions, seeds, out = _resolve(args)
    cells = make_cells(args, conditions, sizes, partitions, seeds)
    config = {
        "command": "human",
        **asdict(args),
        "resolved": {
            "conditions": conditions,
            "condition_sizes": sizes,
            "partitions": list(partitions),
            "seeds": list(seeds),
            "out": str(out),
            "n_cells": len(cells),
            "code": code_version(),
        },
    }
    with run_folder(out, "human") as folder:
        folder.write_config(config)
        return _run(args, out, conditions, sizes, partitions, seeds, cells, config)


def _run(
    args: Args,
    out: Path,
    conditions: list[str],
    sizes: dict[str, int],
    partitions: tuple[int, ...],
    seeds: tuple[int, ...],
    cells: list[dict[str, Any]],
    config: dict[str, Any],
) -> int:
    t0 = time.perf_counter()
    results = run_experiment_cells(args, cells, HUMAN_CELL, out, "human")
    wall = time.perf_counter() - t0
    summary = summarize_human(cells, results)
    cell_seconds = sum(r["data_seconds"] + r["learn_seconds"] + r["eval_seconds"] for r in results)
    header = (
        f"Learning r̂ from human preferences (delivery task): conditions {', '.join(conditions)} "
        f"(sizes {sizes}); partitions {list(partitions)}, seeds {list(seeds)}, "
        f"n for ⌊n/k⌋ = {args.partition_base}\n"
        f"{len(cells)} cells; this invocation {wall:.1f} s wall; the cells' own compute {cell_seconds:.1f} s"
    )
    write_json(
        out / "results.json",
        {"config": config, **summary, "wall_seconds_this_run": wall, "cell_seconds_total": cell_seconds},
    )
    written = [out / "results.json", out / "summary.txt"]
    if FIG6_CONDITION in conditions:
        plot_conditions(
            summary,
            [FIG6_CONDITION],
            out / "fig6.png",
            "Fig. 6: learning r̂ from NO-STATS-UI human preferences",
        )
        written.append(out / "fig6.png")
    plot_conditions(summary, conditions, out / "fig12.png", "Fig. 12: learning r̂ from each UI condition")
    written.append(out / "fig12.png")
    text = format_summary(summary, header)
    write_text(out / "summary.txt", text)
    print(text, end="")
    print("wrote " + ", ".join(str(p) for p in written))
    return 0
