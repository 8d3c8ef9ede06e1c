"""``python train.py absorbing``: learning Â* with and without absorbing-state transitions (thesis Figs. 8–9).

For every random MDP, dataset size and label kind, two datasets of regret-labelled segment pairs are
drawn from the same seed: one as sampled ("with": segments that reach a terminal state continue in
the absorbing state, whose transitions have zero advantage), one where every segment containing a
transition *from* the absorbing state is resampled ("without"; a segment that enters a terminal
state at its last step is kept). Â* is learned from each as a free ``(S, A)`` table with the
partial-return form (:class:`rlhf.learners.AdvantageLearner`) and compared on

* the distribution over start states of ``max_a Â*(s, a)`` (0 for the true A*; Fig. 8),
* the scaled return of greedy Â* and of greedy ``Q*_{r=Â*}`` (Â* used as a reward; Fig. 9),
* paired Wilcoxon signed-rank tests with vs without, per (size, labels) and pooled over sizes.

Thesis: including absorbing transitions moves ``max_a Â*`` toward 0 and raises greedy-Â*
performance (p < 0.0007).

Outputs in ``--out``: ``cells/`` (resumable), ``config.json``, ``results.json``,
``fig8_max_advantage.png``, ``fig9_performance.png``, ``summary.txt``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rlhf.experiments.absorbing import ABSORBING_ARMS, ABSORBING_USES, group_arms, summarize_absorbing
from rlhf.experiments.advantage_cells import advantage_compute_seconds
from rlhf.experiments.stats import NEAR_OPTIMAL_THRESHOLD
from rlhf.plotting import legend_outside, pyplot, save_figure
from rlhf_commands._advantage import (
    ADVANTAGE_CELL,
    USE_LABELS,
    AdvantageArgs,
    resolve_advantage_run,
    run_and_report,
)
from rlhf_commands._flags import fmt_p

QUICK_N_MDPS = 3
QUICK_SIZES: tuple[int, ...] = (1000,)
QUICK_N_STEPS = 200
ARMS = ABSORBING_ARMS
USES = ABSORBING_USES


@dataclass
class Args(AdvantageArgs):
    """Figs. 8–9: learn Â* from regret preferences with and without segments containing transitions
    from the absorbing state; compare max_a Â*, greedy-Â* and greedy Q*_{r=Â*} (Wilcoxon)."""

    out: Path | None = None
    """Run folder (default runs/absorbing, or runs/absorbing-quick with --quick). Reruns resume."""
    quick: bool = False
    """A small version for tests and CI: 3 MDPs, 1000 pairs, noiseless labels, 200 learner steps."""


def _plots(
    out: Path, cells: list[dict[str, Any]], results: list[dict[str, Any]], summary: dict[str, Any]
) -> None:
    plt = pyplot()

    groups = group_arms(cells, results)
    labels_kinds = sorted({k for k, _ in groups})
    sizes = sorted({s for _, s in groups})
    # Fig. 8: histograms of max_a Â* over all start states of all MDPs.
    fig, axes = plt.subplots(
        len(labels_kinds),
        len(sizes),
        figsize=(3.2 * len(sizes) + 0.5, 2.8 * len(labels_kinds)),
        squeeze=False,
    )
    for i, kind in enumerate(labels_kinds):
        for j, size in enumerate(sizes):
            ax = axes[i][j]
            arms = groups[(kind, size)]
            data = {
                arm: np.concatenate([np.asarray(r["max_advantage"], dtype=float) for r in arms[arm].values()])
                for arm in ARMS
            }
            lo = min(float(v.min()) for v in data.values())
            hi = max(float(v.max()) for v in data.values())
            lo, hi = min(lo, -1.0), max(hi, 1.0)
            bins = np.linspace(lo, hi, 41)
            for arm, color in (("with_absorbing", "tab:blue"), ("without_absorbing", "tab:orange")):
                ax.hist(data[arm], bins=bins, alpha=0.55, color=color, label=arm.replace("_", " "))
            ax.axvline(0.0, color="k", lw=0.8, ls="--")
            ax.set_title(f"{kind}, {size} pairs", fontsize=9)
            ax.set_xlabel("max_a Â*(s, a)", fontsize=8)
            if j == 0:
                ax.set_ylabel("states (all MDPs)", fontsize=8)
            ax.tick_params(labelsize=7)
    legend_outside(axes[0][-1])
    fig.suptitle("Fig. 8: max_a Â*(s, a) per state, with vs without absorbing-state transitions", fontsize=10)
    save_figure(fig, out / "fig8_max_advantage.png")
    # Fig. 9: fraction near-optimal and clipped mean scaled return vs dataset size.
    fig, axes = plt.subplots(len(labels_kinds), 2, figsize=(10, 3.4 * len(labels_kinds)), squeeze=False)
    by_key = {(g["labels"], g["size"]): g for g in summary["groups"]}
    styles = {"with_absorbing": "-", "without_absorbing": "--"}
    colors = {"greedy_advantage": "tab:green", "advantage_as_reward": "tab:red"}
    for i, kind in enumerate(labels_kinds):
        for j, (stat, title) in enumerate(
            (
                ("fraction_near_optimal", f"fraction near-optimal (> {NEAR_OPTIMAL_THRESHOLD:g})"),
                ("clipped_mean", "mean scaled return, clipped to [−1, 1]"),
            )
        ):
            ax = axes[i][j]
            for arm in ARMS:
                for use in USES:
                    ys = [by_key[(kind, s)][arm][use][stat] for s in sizes]
                    ax.plot(
                        sizes,
                        ys,
                        styles[arm],
                        marker="o" if arm == "with_absorbing" else "s",
                        mfc=colors[use] if arm == "with_absorbing" else "none",
                        color=colors[use],
                        label=f"{USE_LABELS[use]}, {arm.replace('_', ' ')}",
                    )
            ax.set_xscale("log")
            ax.set_xlabel("preference pairs")
            ax.set_title(f"{kind}: {title}", fontsize=9)
            ax.grid(alpha=0.3)
    legend_outside(axes[0][-1])
    fig.suptitle(
        "Fig. 9: greedy Â* and greedy Q*_{r=Â*} with vs without absorbing-state transitions", fontsize=10
    )
    save_figure(fig, out / "fig9_performance.png")


def summary_text(summary: dict[str, Any], n_mdps: int, seconds: float) -> str:
    lines = [
        f"absorbing (Figs. 8–9): {n_mdps} MDPs, {seconds:.1f} s",
        "with = segments with transitions from the absorbing state kept; without = resampled.",
        "Wilcoxon: paired over MDPs, x = with, y = without (two-sided).",
        "",
        f"{'labels':<10} {'pairs':>7} | {'mean|max Â*| w/wo':>18} | {'greedy Â* near-opt w/wo':>24} {'p':>8} | "
        f"{'Q*_Â* near-opt w/wo':>20} {'p':>8}",
    ]
    for g in summary["groups"]:
        w, wo, t = g["with_absorbing"], g["without_absorbing"], g["wilcoxon_with_vs_without"]
        lines.append(
            f"{g['labels']:<10} {g['size']:>7} | {w['max_advantage']['mean_abs']:>8.3f} / {wo['max_advantage']['mean_abs']:<7.3f} | "
            f"{w['greedy_advantage']['fraction_near_optimal']:>11.2f} / {wo['greedy_advantage']['fraction_near_optimal']:<10.2f} "
            f"{fmt_p(t['greedy_advantage']['pvalue']):>8} | "
            f"{w['advantage_as_reward']['fraction_near_optimal']:>9.2f} / {wo['advantage_as_reward']['fraction_near_optimal']:<8.2f} "
            f"{fmt_p(t['advantage_as_reward']['pvalue']):>8}"
        )
    lines.append("")
    lines.append("pooled over sizes (Wilcoxon with vs without):")
    for kind, p in summary["pooled_over_sizes"].items():
        lines.append(
            f"  {kind}: n = {p['n_pairs']}; greedy Â* mean diff {p['greedy_advantage']['mean_difference']:+.3f} "
            f"(with better on {p['greedy_advantage']['n_x_better']}, without on {p['greedy_advantage']['n_y_better']}), "
            f"p = {fmt_p(p['greedy_advantage']['pvalue'])}; Q*_Â* mean diff {p['advantage_as_reward']['mean_difference']:+.3f}, "
            f"p = {fmt_p(p['advantage_as_reward']['pvalue'])}; mean|max Â*| diff {p['max_abs']['mean_difference']:+.3f}, "
            f"p = {fmt_p(p['max_abs']['pvalue'])}"
        )
    return "\n".join(lines) + "\n"


def run(args: Args) -> int:
    resolved = resolve_advantage_run(
        args,
        "absorbing",
        tuple(ARMS.values()),
        quick_n_mdps=QUICK_N_MDPS,
        quick_sizes=QUICK_SIZES,
        quick_n_steps=QUICK_N_STEPS,
    )
    return run_and_report(
        args,
        experiment="absorbing",
        resolved=resolved,
        cell_fn=ADVANTAGE_CELL,
        summarize=lambda cells, results: summarize_absorbing(
            cells, results, [s["name"] for s in resolved[0]]
        ),
        compute_seconds=advantage_compute_seconds,
        plots=_plots,
        summary_text=summary_text,
        figures=("fig8_max_advantage.png", "fig9_performance.png"),
    )
