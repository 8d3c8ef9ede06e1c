"""§7.3: greedy Â* vs Â* mistaken for a reward vs the shifted Â* used as a reward.

Each cell learns Â* with absorbing-state transitions included
(:func:`rlhf.experiments.advantage_cells.run_advantage_cell`) and scores its three uses.
:func:`summarize_advantage_vs_reward` groups them per (labels, size) and pooled over sizes, runs the
paired Wilcoxon test greedy Â* vs greedy ``Q*_{r=Â*}``, and checks on every cell that the shifted
Â* (max 0 in every state) as a reward gives exactly greedy Â* (Corollary 7.1).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rlhf.experiments.advantage import ADVANTAGE_USES
from rlhf.experiments.stats import summarize_scaled_returns, wilcoxon_paired

__all__ = ["EQUALITY_TOL", "summarize_advantage_vs_reward"]

EQUALITY_TOL = 1e-9
"""Largest |greedy Â* − shifted Â* as reward| scaled-return difference counted as equal."""


def _group_entry(
    labels: str, size: int, rows: list[Mapping[str, Any]]
) -> tuple[dict[str, Any], dict[str, NDArray[np.float64]]]:
    vals = {u: np.array([r[u] for r in rows]) for u in ADVANTAGE_USES}
    gap = np.abs(vals["greedy_advantage"] - vals["shifted_advantage_as_reward"])
    entry = {
        "labels": labels,
        "size": size,
        **{u: summarize_scaled_returns(vals[u]) for u in ADVANTAGE_USES},
        "wilcoxon_greedy_vs_as_reward": wilcoxon_paired(
            vals["greedy_advantage"], vals["advantage_as_reward"]
        ).as_dict(),
        "wilcoxon_greedy_vs_shifted": wilcoxon_paired(
            vals["greedy_advantage"], vals["shifted_advantage_as_reward"]
        ).as_dict(),
        "n_greedy_at_least_as_reward": int(
            np.sum(vals["greedy_advantage"] >= vals["advantage_as_reward"] - EQUALITY_TOL)
        ),
        "shifted_equals_greedy": {
            "max_abs_difference": float(gap.max()),
            "n_mismatch": int(np.sum(gap > EQUALITY_TOL)),
        },
        "max_advantage_mean_abs": float(np.mean([r["max_advantage_mean_abs"] for r in rows])),
    }
    return entry, vals


def summarize_advantage_vs_reward(
    cells: Sequence[Mapping[str, Any]], results: Sequence[Mapping[str, Any]]
) -> dict[str, Any]:
    """Per (labels, size) group, pooled over sizes, and the shift check (the body of results.json)."""
    groups: dict[tuple[str, int], list[Mapping[str, Any]]] = {}
    for cell, res in zip(cells, results):
        groups.setdefault((cell["labels"], cell["size"]), []).append(res)
    out_groups = []
    pooled: dict[str, dict[str, list[float]]] = {}
    for (labels, size), rows in sorted(groups.items()):
        entry, vals = _group_entry(labels, size, rows)
        out_groups.append(entry)
        p = pooled.setdefault(labels, {u: [] for u in ADVANTAGE_USES})
        for u in ADVANTAGE_USES:
            p[u].extend(vals[u].tolist())
    pooled_out = {
        labels: {
            **{u: summarize_scaled_returns(p[u]) for u in ADVANTAGE_USES},
            "wilcoxon_greedy_vs_as_reward": wilcoxon_paired(
                p["greedy_advantage"], p["advantage_as_reward"]
            ).as_dict(),
        }
        for labels, p in pooled.items()
    }
    all_gap = np.array([abs(r["greedy_advantage"] - r["shifted_advantage_as_reward"]) for r in results])
    per_mdp = [
        {
            "mdp": c["mdp"]["name"],
            "size": c["size"],
            "labels": c["labels"],
            **{u: r[u] for u in ADVANTAGE_USES},
            "max_advantage_mean": r["max_advantage_mean"],
            "train_seconds": r["train_seconds"],
        }
        for c, r in zip(cells, results)
    ]
    return {
        "groups": out_groups,
        "pooled_over_sizes": pooled_out,
        "shifted_equals_greedy": {
            "n_cells": int(all_gap.size),
            "n_mismatch": int(np.sum(all_gap > EQUALITY_TOL)),
            "max_abs_difference": float(all_gap.max()) if all_gap.size else 0.0,
        },
        "per_mdp": per_mdp,
    }
