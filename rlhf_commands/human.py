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
from typing import Any, Literal, Mapping

import numpy as np

from rlhf.experiments.runner import run_cells, run_folder
from rlhf.experiments.stats import summarize_scaled_returns, wilcoxon_paired
from rlhf.io import atomic_open, write_json
from rlhf.plotting import pyplot, save_figure
from rlhf_commands._learn import MODELS, code_version, learn_reward, stable_seed
from rlhf_commands._mdps import HUMAN_DATA, build_mdp, delivery_spec, evaluator_for, policy_set_for
from rlhf_commands._run import pick
from rlhf_commands.sweep import MODEL_STYLE

#: Thesis names of the published conditions (SPEC §8).
THESIS_NAMES: dict[str, str] = {
    "Privileged-Control": "NO-STATS-UI",
    "Pr-Privileged": "Σr-UI",
    "Regret-Privileged": "REGRET-UI",
}
FIG6_CONDITION = "Privileged-Control"
DEFAULT_PARTITIONS: tuple[int, ...] = (1, 2, 5, 10, 20)
QUICK_PARTITIONS: tuple[int, ...] = (1, 2)
DEFAULT_SEEDS: tuple[int, ...] = tuple(range(10))
CELL_VERSION = 1


@dataclass
class Args:
    """Figs. 6 and 12: learn r̂ with partial return and regret from partitions of each human condition;
    fraction near-optimal and scaled return on the delivery task, Wilcoxon per condition."""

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
    gamma: float = 0.999
    """Discount of the regret model's values and of the evaluation."""
    out: Path | None = None
    """Run folder (default runs/human, or runs/human-quick with --quick). Reruns resume."""
    backend: Literal["process", "serial", "ray"] = "process"
    """Where cells run: a local process pool, this process, or Ray."""
    workers: int | None = None
    """Parallel workers (default: all CPUs)."""
    quick: bool = False
    """A small version for tests and CI: partitions 1 and 2, seed 0 (flags given explicitly win)."""
    progress: bool = True
    """Show a progress bar."""


# --------------------------------------------------------------------------- data


@functools.lru_cache(maxsize=16)
def _condition_dataset(folder: str, condition: str) -> Any:
    from rlhf.human import load_human_condition

    mdp = build_mdp(delivery_spec())
    return load_human_condition(folder, condition, mdp, mdp.shape)


def partition_indices(n: int, k: int, size: int, seed: int) -> list[np.ndarray]:
    """Shuffle ``range(n)`` with ``seed`` and cut the first ``k·size`` into ``k`` consecutive parts."""
    if k < 1 or size < 1 or k * size > n:
        raise ValueError(f"partitions: cannot cut {k} partitions of {size} pairs from {n} pairs")
    perm = np.random.default_rng(seed).permutation(n)
    return [perm[j * size : (j + 1) * size] for j in range(k)]


def run_human_cell(cell: Mapping[str, Any]) -> dict[str, Any]:
    """Learn r̂ from one partition of one condition with the cell's model; score its policy."""
    t0 = time.perf_counter()
    spec = delivery_spec()
    mdp = build_mdp(spec)
    evaluator = evaluator_for(spec, cell["gamma"])
    full = _condition_dataset(cell["data"], cell["condition"])
    idx = partition_indices(len(full), cell["partitions"], cell["size"], cell["seed"])[cell["part"]]
    dataset = full.subset(np.sort(idx))
    policy_set = (
        policy_set_for(spec, cell["gamma"])
        if cell["model"] == "regret" and cell["method"] == "successor_features"
        else None
    )
    t1 = time.perf_counter()
    reward, info = learn_reward(
        mdp,
        dataset,
        cell["model"],
        features="reward",
        method=cell["method"],
        seed=stable_seed("learner", dict(cell)),
        gamma=cell["gamma"],
        policy_set=policy_set,
    )
    t2 = time.perf_counter()
    scaled = evaluator.scaled_return(evaluator.policy_for_reward(reward))
    t3 = time.perf_counter()
    return {
        "scaled_return": float(scaled),
        "near_optimal": bool(scaled > 0.9),
        "n_pairs": len(dataset),
        "data_seconds": t1 - t0,
        "learn_seconds": t2 - t1,
        "eval_seconds": t3 - t2,
        **{k: v for k, v in info.items() if k != "train_seconds"},
    }


# --------------------------------------------------------------------------- the command


def _resolve(args: Args) -> tuple[list[str], dict[str, int], tuple[int, ...], tuple[int, ...], Path]:
    from rlhf.human import find_human_conditions

    found = find_human_conditions(args.data)
    if not found:
        raise ValueError(
            f"--data: no human conditions (<C>_full_filtered_segment_pairs.npy + _Y.npy) in {args.data}"
        )
    known = list(THESIS_NAMES)
    ordered = sorted(found, key=lambda c: (known.index(c) if c in known else len(known), c))
    conditions = list(args.conditions) or ordered
    missing = [c for c in conditions if c not in found]
    if missing:
        raise ValueError(f"--conditions: {', '.join(missing)} not in {args.data} (found: {', '.join(found)})")
    partitions = tuple(
        pick(args.partitions, args.quick, default=DEFAULT_PARTITIONS, quick_default=QUICK_PARTITIONS)
    )
    seeds = tuple(pick(args.seeds, args.quick, default=DEFAULT_SEEDS, quick_default=(0,)))
    if not partitions or any(k < 1 for k in partitions):
        raise ValueError(f"--partitions: expected positive numbers of partitions, got {list(partitions)}")
    if not seeds:
        raise ValueError("--seeds: expected at least one seed")
    if not args.models:
        raise ValueError("--models: expected at least one of partial_return, regret")
    if not 0.0 < args.gamma < 1.0:
        raise ValueError(f"--gamma: expected a discount in (0, 1), got {args.gamma}")
    sizes = {c: len(_condition_dataset(str(Path(args.data).resolve()), c)) for c in conditions}
    out = args.out or Path("runs/human-quick" if args.quick else "runs/human")
    return conditions, sizes, tuple(sorted(set(partitions))), seeds, out


def make_cells(
    args: Args,
    conditions: list[str],
    sizes: dict[str, int],
    partitions: tuple[int, ...],
    seeds: tuple[int, ...],
) -> list[dict[str, Any]]:
    data = str(Path(args.data).resolve())
    base_min = min(sizes.values())
    cells = []
    # Seed-major order: a run stopped early has every condition and k for the seeds it finished.
    for seed in seeds:
        for cond in conditions:
            base = base_min if args.partition_base == "min" else sizes[cond]
            for k in partitions:
                size = base // k
                if size < 1:
                    raise ValueError(f"--partitions: {k} partitions of {base} pairs leave none per partition")
                for part in range(k):
                    for model in args.models:
                        cells.append(
                            {
                                "experiment": "human",
                                "version": CELL_VERSION,
                                "data": data,
                                "condition": cond,
                                "partitions": k,
                                "size": size,
                                "seed": seed,
                                "part": part,
                                "model": model,
                                "method": args.method,
                                "gamma": args.gamma,
                            }
                        )
    return cells


def aggregate(cells: list[dict[str, Any]], results: list[dict[str, Any]]) -> dict[str, Any]:
    table: dict[tuple[str, int, str], dict[tuple[int, int], float]] = {}
    size_of: dict[tuple[str, int], int] = {}
    for cell, res in zip(cells, results):
        key = (cell["condition"], cell["partitions"], cell["model"])
        table.setdefault(key, {})[(cell["seed"], cell["part"])] = res["scaled_return"]
        size_of[(cell["condition"], cell["partitions"])] = cell["size"]
    conditions = list(dict.fromkeys(c["condition"] for c in cells))
    partitions = sorted({k[1] for k in table})
    models = sorted({k[2] for k in table}, key=MODELS.index)
    groups, tests = [], []
    for cond in conditions:
        for k in partitions:
            for model in models:
                vals = list(table.get((cond, k, model), {}).values())
                groups.append(
                    {
                        "condition": cond,
                        "thesis_name": THESIS_NAMES.get(cond, cond),
                        "partitions": k,
                        "partition_size": size_of[(cond, k)],
                        "model": model,
                        **summarize_scaled_returns(vals),
                    }
                )
            if {"regret", "partial_return"} <= set(models):
                reg, pr = table[(cond, k, "regret")], table[(cond, k, "partial_return")]
                units = sorted(set(reg) & set(pr))
                x, y = [reg[u] for u in units], [pr[u] for u in units]
                sr, sp = summarize_scaled_returns(x), summarize_scaled_returns(y)
                tests.append(
                    {
                        "condition": cond,
                        "partitions": k,
                        "partition_size": size_of[(cond, k)],
                        "regret_fraction_near_optimal": sr["fraction_near_optimal"],
                        "partial_return_fraction_near_optimal": sp["fraction_near_optimal"],
                        "wilcoxon": wilcoxon_paired(x, y).as_dict(),
                    }
                )
    return {
        "conditions": conditions,
        "partitions": partitions,
        "models": models,
        "groups": groups,
        "wilcoxon": tests,
    }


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
                ("fraction_near_optimal", "fraction near-optimal (> 0.9)"),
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
    axes[0][0].legend(loc="lower right")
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
    results = run_cells(
        cells,
        run_human_cell,
        out,
        backend=args.backend,
        n_workers=args.workers,
        progress=args.progress,
        desc="human",
    )
    wall = time.perf_counter() - t0
    summary = aggregate(cells, results)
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
    with atomic_open(out / "summary.txt", "w") as f:
        f.write(text)
    print(text, end="")
    print("wrote " + ", ".join(str(p) for p in written))
    return 0
