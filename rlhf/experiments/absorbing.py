"""Figs. 8–9: learning Â* with and without absorbing-state transitions (thesis §7.2).

Two datasets per (MDP, size, labels) are drawn from the same seed: one as sampled ("with": segments
that reach a terminal state continue in the absorbing state, whose transitions have zero advantage),
one where every segment containing a transition *from* the absorbing state is resampled ("without").
Both learn Â* (:func:`rlhf.experiments.advantage_cells.run_advantage_cell`);
:func:`summarize_absorbing` compares ``max_a Â*`` and the scaled returns of greedy Â* and greedy
``Q*_{r=Â*}`` with paired Wilcoxon tests, per (labels, size) and pooled over sizes.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rlhf.experiments.protocol_cells import per_state_max_test
from rlhf.experiments.stats import summarize_scaled_returns, wilcoxon_paired

__all__ = ["ABSORBING_ARMS", "ABSORBING_USES", "group_arms", "max_advantage_summary", "summarize_absorbing"]

ABSORBING_ARMS: dict[str, bool] = {"with_absorbing": True, "without_absorbing": False}
"""Arm name → whether segments with transitions from the absorbing state are kept."""
ABSORBING_USES: tuple[str, ...] = ("greedy_advantage", "advantage_as_reward")

Results = Sequence[Mapping[str, Any]]


def group_arms(
    cells: Sequence[Mapping[str, Any]], results: Results
) -> dict[tuple[str, int], dict[str, dict[str, Mapping[str, Any]]]]:
    """``{(labels, size): {arm: {mdp_name: result}}}``."""
    groups: dict[tuple[str, int], dict[str, dict[str, Mapping[str, Any]]]] = {}
    for cell, res in zip(cells, results):
        arm = "with_absorbing" if cell["include_absorbing"] else "without_absorbing"
        g = groups.setdefault((cell["labels"], cell["size"]), {a: {} for a in ABSORBING_ARMS})
        g[arm][cell["mdp"]["name"]] = res
    return groups


def max_advantage_summary(values: NDArray[np.float64]) -> dict[str, float]:
    """Distribution facts of ``max_a Â*(s, a)`` values (0 for the true A*)."""
    return {
        "n_states": int(values.size),
        "mean": float(values.mean()),
        "median": float(np.median(values)),
        "mean_abs": float(np.abs(values).mean()),
        "std": float(values.std()),
        "fraction_within_1": float(np.mean(np.abs(values) <= 1.0)),
        "min": float(values.min()),
        "max": float(values.max()),
    }


def _arm_entry(rows: list[Mapping[str, Any]]) -> tuple[dict[str, Any], dict[str, NDArray[np.float64]]]:
    vals = {u: np.array([r[u] for r in rows]) for u in (*ABSORBING_USES, "shifted_advantage_as_reward")}
    vals["max_abs"] = np.array([r["max_advantage_mean_abs"] for r in rows])
    all_max = np.concatenate([np.asarray(r["max_advantage"], dtype=float) for r in rows])
    entry = {
        **{u: summarize_scaled_returns(vals[u]) for u in ABSORBING_USES},
        "max_advantage": max_advantage_summary(all_max),
        "mean_train_seconds": float(np.mean([r["train_seconds"] for r in rows])),
        "fraction_pairs_with_absorbing": float(np.mean([r["fraction_pairs_with_absorbing"] for r in rows])),
    }
    return entry, vals


def summarize_absorbing(
    cells: Sequence[Mapping[str, Any]], results: Results, mdp_names: Sequence[str]
) -> dict[str, Any]:
    """Per (labels, size) group and pooled over sizes per label kind (the body of results.json).

    Wilcoxon tests are paired over MDPs, x = with, y = without (two-sided).
    """
    groups = group_arms(cells, results)
    out_groups: list[dict[str, Any]] = []
    pooled: dict[str, dict[str, list[float]]] = {}
    for (labels, size), arms in sorted(groups.items()):
        entry: dict[str, Any] = {"labels": labels, "size": size}
        per_arm: dict[str, dict[str, NDArray[np.float64]]] = {}
        for arm in ABSORBING_ARMS:
            entry[arm], per_arm[arm] = _arm_entry([arms[arm][n] for n in mdp_names])
        w, wo = per_arm["with_absorbing"], per_arm["without_absorbing"]
        entry["wilcoxon_with_vs_without"] = {
            **{u: wilcoxon_paired(w[u], wo[u]).as_dict() for u in ABSORBING_USES},
            # Per MDP mean |max_a Â*|: x = with, y = without; a negative mean difference = closer to 0 with.
            "max_advantage_mean_abs": wilcoxon_paired(w["max_abs"], wo["max_abs"]).as_dict(),
        }
        rows_w = [arms["with_absorbing"][n] for n in mdp_names]
        rows_wo = [arms["without_absorbing"][n] for n in mdp_names]
        if all("max_advantage_all_states" in r for r in (*rows_w, *rows_wo)):
            # The authors' Fig.-8 statistic (protocol cells record max_a Â* on every state).
            entry["wilcoxon_with_vs_without"]["max_abs_per_state_all_states"] = per_state_max_test(
                rows_w, rows_wo
            )
        out_groups.append(entry)
        p = pooled.setdefault(labels, {})
        for arm, vals in per_arm.items():
            for k in (*ABSORBING_USES, "max_abs"):
                p.setdefault(f"{arm}:{k}", []).extend(vals[k].tolist())
    pooled_tests = {
        labels: {
            "n_pairs": len(p["with_absorbing:greedy_advantage"]),
            **{
                k: wilcoxon_paired(p[f"with_absorbing:{k}"], p[f"without_absorbing:{k}"]).as_dict()
                for k in (*ABSORBING_USES, "max_abs")
            },
        }
        for labels, p in pooled.items()
    }
    per_mdp = [
        {
            "mdp": c["mdp"]["name"],
            "size": c["size"],
            "labels": c["labels"],
            "include_absorbing": c["include_absorbing"],
            **{u: r[u] for u in (*ABSORBING_USES, "shifted_advantage_as_reward")},
            "max_advantage_mean": r["max_advantage_mean"],
            "max_advantage_mean_abs": r["max_advantage_mean_abs"],
            "train_seconds": r["train_seconds"],
        }
        for c, r in zip(cells, results)
    ]
    return {"groups": out_groups, "pooled_over_sizes": pooled_tests, "per_mdp": per_mdp}
