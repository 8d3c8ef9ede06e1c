"""The report of the neural comparison (:mod:`rlhf.experiments.neural`): ``results.json``'s summary over
seeds and ``curves.png``."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

__all__ = ["METHODS", "PPO_METHODS", "curve_bands", "plot_curves", "summarize"]

METHODS: tuple[str, ...] = (
    "greedy_advantage",
    "ppo_partial_return",
    "ppo_regret",
    "ppo_true_reward",
    "random",
)
PPO_METHODS: tuple[str, ...] = ("ppo_partial_return", "ppo_regret", "ppo_true_reward")


def _mean(values: Sequence[float | None]) -> float | None:
    if not values or any(v is None for v in values):
        return None
    return float(np.mean([cast("float", v) for v in values]))


def summarize(env_id: str, teacher: str, per_seed: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """``results.json``: ``{"env", "teacher", "n_pairs", "methods": {name: {"true_return",
    "true_return_std", "scaled_return"}}}`` (means and standard deviations over seeds)."""
    methods = {}
    for name in METHODS:
        returns = [float(s["methods"][name]["true_return"]) for s in per_seed]
        methods[name] = {
            "true_return": float(np.mean(returns)),
            "true_return_std": float(np.std(returns)) if len(returns) > 1 else 0.0,
            "scaled_return": _mean([s["methods"][name]["scaled_return"] for s in per_seed]),
        }
    n_pairs = [int(s["n_pairs"]) for s in per_seed]
    return {
        "env": env_id,
        "teacher": teacher,
        "n_pairs": round(float(np.mean(n_pairs))) if n_pairs else 0,
        "methods": methods,
    }


def curve_bands(per_seed: Sequence[Mapping[str, Any]], method: str) -> tuple[NDArray[np.float64], ...]:
    """``(timesteps, mean, std)`` of a PPO method's true-return curve over seeds (on the shortest grid)."""
    curves = [np.asarray(s["curves"][method], dtype=np.float64) for s in per_seed if s["curves"].get(method)]
    if not curves:
        empty = np.zeros(0)
        return empty, empty, empty
    n = min(len(c) for c in curves)
    stack = np.stack([c[:n] for c in curves])
    return stack[0, :, 0], stack[:, :, 1].mean(axis=0), stack[:, :, 1].std(axis=0)


def plot_curves(
    per_seed: Sequence[Mapping[str, Any]],
    summary: Mapping[str, Any],
    oracle_kind: str,
    oracle_return: float | None,
    path: Path,
) -> Path:
    """``curves.png``: PPO's true return against timesteps (mean ± std over seeds, shaded), with greedy
    Â*, random and the oracle as horizontal lines."""
    from rlhf.plotting import pyplot, save_figure

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for name in PPO_METHODS:
        x, mean, std = curve_bands(per_seed, name)
        if x.size:
            (line,) = ax.plot(x, mean, label=name)
            ax.fill_between(x, mean - std, mean + std, color=line.get_color(), alpha=0.2)
    styles = {"greedy_advantage": ("k", "--"), "random": ("grey", ":")}
    for name, (color, style) in styles.items():
        ax.axhline(summary["methods"][name]["true_return"], color=color, linestyle=style, label=name)
    if oracle_return is not None:
        ax.axhline(oracle_return, color="tab:green", linestyle="-.", label=f"oracle ({oracle_kind})")
    ax.set_xlabel("PPO timesteps")
    ax.set_ylabel("true return (mean over episodes)")
    n = len(per_seed)
    ax.set_title(f"{summary['env']}: {summary['teacher']} teacher, {summary['n_pairs']} pairs, {n} seed(s)")
    ax.legend(fontsize=8)
    return save_figure(fig, path)
