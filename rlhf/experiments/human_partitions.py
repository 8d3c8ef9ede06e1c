"""Figs. 6 and 12: learning r̂ from partitions of real human preferences (thesis §6).

For every UI condition, number of partitions k and seed, the condition's pairs are shuffled with the
seed and cut into k partitions of ⌊n/k⌋ pairs (REFERENCE A4: n = the smallest condition's size, so
every condition learns from equally many pairs; ``partition_base="own"`` uses each condition's own
size). Each preference model learns r̂ = φᵀw from each partition
(:func:`rlhf.experiments.reward_learning.learn_reward`); the optimal policy of r̂ is scored on the
task's MDP under the true reward. :func:`summarize_human` groups by (condition, k, model) and runs
the paired Wilcoxon test regret vs partial return over the seed × partition runs.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from rlhf.datasets import PreferenceDataset
from rlhf.experiments.domain import ExperimentDomain, build_mdp, evaluator_for, policy_set_for
from rlhf.experiments.reward_learning import (
    MODELS,
    REGRET_METHODS,
    RegretMethod,
    RewardModel,
    learn_reward,
    score_reward,
)
from rlhf.experiments.seeds import stable_seed
from rlhf.experiments.stats import summarize_scaled_returns, wilcoxon_paired

__all__ = [
    "HUMAN_CELL_VERSION",
    "THESIS_NAMES",
    "HumanDataDomain",
    "HumanSettings",
    "condition_dataset",
    "human_cells",
    "order_conditions",
    "partition_indices",
    "run_human_cell",
    "summarize_human",
]

#: Thesis names of the published conditions (SPEC §8).
THESIS_NAMES: dict[str, str] = {
    "Privileged-Control": "NO-STATS-UI",
    "Pr-Privileged": "Σr-UI",
    "Regret-Privileged": "REGRET-UI",
}
HUMAN_CELL_VERSION = 1


@runtime_checkable
class HumanDataDomain(ExperimentDomain, Protocol):
    """A domain with human preference data: the MDP the data were collected on, and its importer."""

    def human_mdp_spec(self) -> dict[str, Any]:
        """The spec of the MDP the human data were collected on."""
        ...

    def human_dataset(self, folder: str, condition: str) -> PreferenceDataset:
        """All pairs of one condition in ``folder`` (the domain's published format)."""
        ...


@functools.lru_cache(maxsize=16)
def _condition_dataset(domain: HumanDataDomain, folder: str, condition: str) -> PreferenceDataset:
    return domain.human_dataset(folder, condition)


def condition_dataset(domain: HumanDataDomain, folder: str, condition: str) -> PreferenceDataset:
    """``domain.human_dataset(folder, condition)``, cached per process."""
    return _condition_dataset(domain, str(folder), str(condition))


def order_conditions(found: Sequence[str]) -> list[str]:
    """The thesis' conditions first, in the thesis' order, then the others by name."""
    known = list(THESIS_NAMES)
    return sorted(found, key=lambda c: (known.index(c) if c in known else len(known), c))


def partition_indices(n: int, k: int, size: int, seed: int) -> list[NDArray[np.int64]]:
    """Shuffle ``range(n)`` with ``seed`` and cut the first ``k·size`` into ``k`` consecutive parts."""
    if k < 1 or size < 1 or k * size > n:
        raise ValueError(f"partitions: cannot cut {k} partitions of {size} pairs from {n} pairs")
    perm = np.random.default_rng(seed).permutation(n)
    return [perm[j * size : (j + 1) * size] for j in range(k)]


@dataclass(frozen=True)
class HumanSettings:
    """The grid of the human-data experiment (validated; ``partitions`` sorted and deduplicated).

    Attributes:
        partitions: numbers of partitions k (each run learns from ⌊n/k⌋ pairs).
        seeds: shuffle seeds.
        partition_base: n in ⌊n/k⌋: the smallest condition's size (``"min"``) or each one's (``"own"``).
        models: preference models that learn r̂.
        method: how the regret model gets V*/Q* of r̂.
        gamma: discount of the regret model's values and of the evaluation, in (0, 1).
    """

    partitions: tuple[int, ...]
    seeds: tuple[int, ...]
    partition_base: Literal["min", "own"] = "min"
    models: tuple[Literal["partial_return", "regret"], ...] = ("partial_return", "regret")
    method: RegretMethod = "successor_features"
    gamma: float = 0.999

    def __post_init__(self) -> None:
        if not self.partitions or any(k < 1 for k in self.partitions):
            raise ValueError(
                f"partitions: expected positive numbers of partitions, got {list(self.partitions)}"
            )
        object.__setattr__(self, "partitions", tuple(sorted(set(self.partitions))))
        if not self.seeds:
            raise ValueError("seeds: expected at least one seed")
        if self.partition_base not in ("min", "own"):
            raise ValueError(f"partition_base: expected 'min' or 'own', got {self.partition_base!r}")
        if not self.models or any(m not in MODELS for m in self.models):
            raise ValueError(
                f"models: expected at least one of partial_return, regret, got {list(self.models)}"
            )
        if self.method not in REGRET_METHODS:
            raise ValueError(f"method: expected 'successor_features' or 'exact', got {self.method!r}")
        if not 0.0 < self.gamma < 1.0:
            raise ValueError(f"gamma: expected a discount in (0, 1), got {self.gamma}")


def human_cells(settings: HumanSettings, data: str, sizes: Mapping[str, int]) -> list[dict[str, Any]]:
    """One JSON-able cell per (seed, condition, k, partition, model), seed-major (a run stopped early
    has every condition and k for the seeds it finished).

    Args:
        data: the folder of the human data (absolute).
        sizes: number of pairs of each condition to use, in order.
    """
    base_min = min(sizes.values())
    cells = []
    for seed in settings.seeds:
        for cond in sizes:
            base = base_min if settings.partition_base == "min" else sizes[cond]
            for k in settings.partitions:
                size = base // k
                if size < 1:
                    raise ValueError(f"partitions: {k} partitions of {base} pairs leave none per partition")
                for part in range(k):
                    for model in settings.models:
                        cells.append(
                            {
                                "experiment": "human",
                                "version": HUMAN_CELL_VERSION,
                                "data": data,
                                "condition": cond,
                                "partitions": k,
                                "size": size,
                                "seed": seed,
                                "part": part,
                                "model": model,
                                "method": settings.method,
                                "gamma": settings.gamma,
                            }
                        )
    return cells


def run_human_cell(cell: Mapping[str, Any], domain: HumanDataDomain) -> dict[str, Any]:
    """Learn r̂ from one partition of one condition with the cell's model; score its policy."""
    t0 = time.perf_counter()
    spec, gamma = domain.human_mdp_spec(), float(cell["gamma"])
    mdp = build_mdp(domain, spec)
    evaluator = evaluator_for(domain, spec, gamma)
    full = condition_dataset(domain, cell["data"], cell["condition"])
    idx = partition_indices(len(full), cell["partitions"], cell["size"], cell["seed"])[cell["part"]]
    dataset = full.subset(np.sort(idx))
    model = RewardModel(cell["model"], "reward", cell["method"], gamma)
    policy_set = policy_set_for(domain, spec, gamma) if model.needs_policy_set else None
    t1 = time.perf_counter()
    reward, info = learn_reward(
        mdp, dataset, model, seed=stable_seed("learner", dict(cell)), policy_set=policy_set
    )
    t2 = time.perf_counter()
    score = score_reward(evaluator, reward)
    t3 = time.perf_counter()
    return {
        **score,
        "n_pairs": len(dataset),
        "data_seconds": t1 - t0,
        "learn_seconds": t2 - t1,
        "eval_seconds": t3 - t2,
        **{k: v for k, v in info.items() if k != "train_seconds"},
    }


def _group(
    cells: Sequence[Mapping[str, Any]], results: Sequence[Mapping[str, Any]]
) -> tuple[dict[tuple[str, int, str], dict[tuple[int, int], float]], dict[tuple[str, int], int]]:
    table: dict[tuple[str, int, str], dict[tuple[int, int], float]] = {}
    size_of: dict[tuple[str, int], int] = {}
    for cell, res in zip(cells, results):
        key = (cell["condition"], cell["partitions"], cell["model"])
        table.setdefault(key, {})[(cell["seed"], cell["part"])] = res["scaled_return"]
        size_of[(cell["condition"], cell["partitions"])] = cell["size"]
    return table, size_of


def summarize_human(
    cells: Sequence[Mapping[str, Any]], results: Sequence[Mapping[str, Any]]
) -> dict[str, Any]:
    """Per (condition, k, model) summary and per (condition, k) paired Wilcoxon regret vs partial return.

    Returns:
        ``{"conditions", "partitions", "models", "groups", "wilcoxon"}`` (the body of results.json).
    """
    table, size_of = _group(cells, results)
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
