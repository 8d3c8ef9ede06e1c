"""``python train.py advantage-vs-reward``: greedy Â* vs Â* mistaken for reward vs shifted Â* (thesis §7.3).

For every random MDP (default 90, as the thesis), dataset size and label kind, Â* is learned from
regret-labelled preferences (absorbing-state transitions included) as a free ``(S, A)`` table with the
partial-return form, and used three ways (:mod:`rlhf.experiments.advantage`):

* ``greedy_advantage`` — greedy Â* (no RL);
* ``advantage_as_reward`` — greedy ``Q*_{r=Â*}``: value iteration with Â* as the reward;
* ``shifted_advantage_as_reward`` — the same with ``Â*(s, a) − max_a' Â*(s, a')``, which has max 0 in
  every state, so by Corollary 7.1 its optimal policy *is* greedy Â* (the command checks this on
  every cell and reports any mismatch).

Scaled returns under the true reward, fraction near-optimal (> 0.9), clipped means, paired Wilcoxon
tests greedy Â* vs ``Q*_{r=Â*}`` per (size, labels) and pooled over sizes.

Thesis: greedy Â* ≥ greedy ``Q*_{r=Â*}``, equal when Â* is shifted to max 0.

Outputs in ``--out``: ``cells/`` (resumable; the same cells as ``train.py absorbing``'s "with" arm),
``config.json``, ``results.json``, ``advantage_vs_reward.png``, ``summary.txt``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rlhf.experiments.advantage import ADVANTAGE_USES
from rlhf.experiments.advantage_cells import advantage_compute_seconds
from rlhf.experiments.advantage_vs_reward import summarize_advantage_vs_reward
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
QUICK_SIZES: tuple[int, ...] = (300, 1000)
QUICK_N_STEPS = 200


@dataclass
class Args(AdvantageArgs):
    """§7.3: greedy Â* vs greedy Q*_{r=Â*} (Â* used as a reward) vs the shifted Â* used as a reward,
    on random MDPs; scaled returns, fraction near-optimal, Wilcoxon."""

    gamma: float = 0.999
    """Discount of the labels' A*, of value iteration on Â* and of the evaluation."""
    out: Path | None = None
    """Run folder (default runs/advantage-vs-reward, or …-quick with --quick). Reruns resume."""
    quick: bool = False
    """A small version for tests and CI: 3 MDPs, 300 and 1000 pairs, noiseless labels, 200 learner steps."""


def _plot(out: Path, summary: dict[str, Any]) -> None:
    plt = pyplot()

    kinds = sorted({g["labels"] for g in summary["groups"]})
    fig, axes = plt.subplots(len(kinds), 2, figsize=(10, 3.4 * len(kinds)), squeeze=False)
    colors = {
        "greedy_advantage": "tab:green",
        "advantage_as_reward": "tab:red",
        "shifted_advantage_as_reward": "tab:blue",
    }
    styles = {"greedy_advantage": "-", "advantage_as_reward": "-", "shifted_advantage_as_reward": ":"}
    for i, kind in enumerate(kinds):
        rows = [g for g in summary["groups"] if g["labels"] == kind]
        sizes = [g["size"] for g in rows]
        for j, (stat, title) in enumerate(
            (
                ("fraction_near_optimal", f"fraction near-optimal (> {NEAR_OPTIMAL_THRESHOLD:g})"),
                ("clipped_mean", "mean scaled return, clipped to [−1, 1]"),
            )
        ):
            ax = axes[i][j]
            for u in ADVANTAGE_USES:
                ax.plot(
                    sizes,
                    [g[u][stat] for g in rows],
                    styles[u],
                    marker="o",
                    color=colors[u],
                    lw=2.5 if u == "shifted_advantage_as_reward" else 1.5,
                    label=USE_LABELS[u],
                )
            ax.set_xscale("log")
            ax.set_xlabel("preference pairs")
            ax.set_title(f"{kind}: {title}", fontsize=9)
            ax.grid(alpha=0.3)
    legend_outside(axes[0][-1])
    fig.suptitle("§7.3: greedy Â* vs Â* used as a reward vs shifted Â* used as a reward", fontsize=10)
    save_figure(fig, out / "advantage_vs_reward.png")


def summary_text(summary: dict[str, Any], n_mdps: int, seconds: float) -> str:
    lines = [
        f"advantage-vs-reward (§7.3): {n_mdps} MDPs, {seconds:.1f} s",
        "near-optimal fraction (clipped mean) of greedy Â* | greedy Q*_{r=Â*} | greedy Q*_{r=shifted Â*}; "
        "Wilcoxon greedy Â* vs Q*_{r=Â*} (two-sided)",
        "",
    ]
    for g in summary["groups"]:
        t = g["wilcoxon_greedy_vs_as_reward"]
        cols = " | ".join(
            f"{g[u]['fraction_near_optimal']:.2f} ({g[u]['clipped_mean']:+.2f})" for u in ADVANTAGE_USES
        )
        lines.append(
            f"{g['labels']:<10} {g['size']:>7}: {cols}; greedy ≥ as-reward on {g['n_greedy_at_least_as_reward']}/"
            f"{g['greedy_advantage']['n']}, mean diff {t['mean_difference']:+.3f}, p = {fmt_p(t['pvalue'])}"
        )
    lines.append("")
    for kind, p in summary["pooled_over_sizes"].items():
        t = p["wilcoxon_greedy_vs_as_reward"]
        lines.append(
            f"pooled {kind}: greedy Â* better on {t['n_x_better']}, Q*_{{r=Â*}} better on {t['n_y_better']} "
            f"of {t['n']}; p = {fmt_p(t['pvalue'])}"
        )
    s = summary["shifted_equals_greedy"]
    lines.append(
        f"shifted Â* as reward == greedy Â*: {s['n_cells'] - s['n_mismatch']}/{s['n_cells']} cells "
        f"(max |difference| {s['max_abs_difference']:.2e})"
    )
    return "\n".join(lines) + "\n"


def run(args: Args) -> int:
    return run_and_report(
        args,
        experiment="advantage-vs-reward",
        resolved=resolve_advantage_run(
            args,
            "advantage-vs-reward",
            (True,),
            quick_n_mdps=QUICK_N_MDPS,
            quick_sizes=QUICK_SIZES,
            quick_n_steps=QUICK_N_STEPS,
        ),
        cell_fn=ADVANTAGE_CELL,
        summarize=summarize_advantage_vs_reward,
        compute_seconds=advantage_compute_seconds,
        plots=lambda out, cells, results, summary: _plot(out, summary),
        summary_text=summary_text,
        figures=("advantage_vs_reward.png",),
    )
