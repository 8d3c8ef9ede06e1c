"""Which protocol difference flips which result of thesis §7 (Figs. 9 and 10): the ablation.

Starting from the authors' protocol (:data:`~rlhf.experiments.protocols.AUTHORS`), each *step*
switches exactly one difference to ours (:data:`~rlhf.experiments.protocols.PROJECT`) and the two
figures are recomputed:

* **Fig. 9** cells: Â* learned with and without absorbing transitions (the protocol's without-rule),
  scored as greedy Â* and as Â* used as a reward; the per-state ``|max_a Â*|`` over all states
  (terminal ones included, the authors' Fig.-8 statistic).
* **Fig. 10** cells: Q-learning (:mod:`rlhf.experiments.protocol_qlearning`) on the true r, on the
  exact A*_r and on the learned Â*_r (absorbing transitions included), AAC per MDP.

Cells are JSON-able dicts holding only the settings their result depends on, so a step that does not
touch a figure reuses the baseline's cells (equal cells are computed once by
:func:`rlhf.experiments.runner.run_cells`). The cell functions take the MDP and its evaluator from
the caller (the command builds them), so nothing here imports the delivery domain.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any, Mapping, Sequence

import numpy as np

from rlhf.evaluation import PolicyEvaluator
from rlhf.experiments.protocol_qlearning import q_learning_curve
from rlhf.experiments.protocols import (
    AUTHORS,
    PROJECT,
    LabelSettings,
    LearnerSettings,
    Protocol,
    QLearningSettings,
    learn_advantage,
    make_protocol_dataset,
)
from rlhf.experiments.runner import cell_key
from rlhf.experiments.stats import wilcoxon_paired
from rlhf.planning import max_entropy_optimal_policy, value_iteration
from rlhf.types import MDPArrays, TabularMDP, as_tabular_mdp

__all__ = [
    "ABLATION_STEPS",
    "LEARNER_GRID",
    "AblationStep",
    "fig9_cells",
    "fig10_cells",
    "run_fig9_cell",
    "run_fig10_cell",
    "run_table_cell",
    "summarize_fig9",
    "summarize_fig10",
    "summarize_validation",
    "table_cell",
    "validation_cells",
    "with_table",
]

FIG10_REWARDS: tuple[str, ...] = ("true_reward", "optimal_advantage", "learned_advantage")


@dataclass(frozen=True)
class AblationStep:
    """One row of the ablation: the authors' protocol with one difference switched to ours."""

    name: str
    description: str
    protocol: Protocol
    figures: tuple[str, ...]
    """The figures this difference can change (``"fig9"``, ``"fig10"``); the others reuse the baseline."""


def _switch(name: str, description: str, figures: tuple[str, ...], **changes: Any) -> AblationStep:
    return AblationStep(name, description, replace(AUTHORS, name=name, **changes), figures)


ABLATION_STEPS: tuple[AblationStep, ...] = (
    AblationStep("authors", "the authors' protocol (baseline)", AUTHORS, ("fig9", "fig10")),
    _switch(
        "without_rule",
        "without-arm: resample segments with transitions from the absorbing state (keep terminal entries)",
        ("fig9",),
        without_rule=PROJECT.without_rule,
    ),
    _switch(
        "learner",
        "Â* learner: Adam 0.05, best-loss selection, zero init",
        ("fig9", "fig10"),
        learner=PROJECT.learner,
    ),
    _switch(
        "label_form",
        "noiseless labels: compare at 1e-9 relative tolerance instead of rounding to 2 dp",
        ("fig9", "fig10"),
        labels=PROJECT.labels,
    ),
    _switch(
        "q_tie_break",
        "Q-learning behaviour ties broken at random instead of by first index",
        ("fig10",),
        qlearning=replace(AUTHORS.qlearning, tie_break=PROJECT.qlearning.tie_break),
    ),
    _switch(
        "budget_unit",
        "Q-learning budget 100 000 env steps scored every 1000 instead of 1601 episodes every 20",
        ("fig10",),
        qlearning=replace(
            AUTHORS.qlearning,
            budget_unit=PROJECT.qlearning.budget_unit,
            budget=PROJECT.qlearning.budget,
            eval_every=PROJECT.qlearning.eval_every,
        ),
    ),
    _switch(
        "eval_tie_tol",
        "evaluated greedy policies uniform over maxima within 1e-6 instead of exactly equal ones",
        ("fig9", "fig10"),
        eval_tie_tol=PROJECT.eval_tie_tol,
        qlearning=replace(AUTHORS.qlearning, eval_tie_tol=PROJECT.qlearning.eval_tie_tol),
    ),
    _switch(
        "fig10_pairs",
        "Fig. 10's Â* from 10 000 pairs instead of 100 000",
        ("fig10",),
        fig10_pairs=PROJECT.fig10_pairs,
    ),
    _switch(
        "near_optimal_rule",
        "near-optimal = scaled return > 0.9 instead of >= 0.9",
        ("fig9",),
        near_optimal_inclusive=PROJECT.near_optimal_inclusive,
    ),
    AblationStep("project", "our protocol (every difference switched)", PROJECT, ("fig9", "fig10")),
)
"""The rows of the ablation. The ε schedule is not a row: both protocols multiply ε₀ = 0.4 by 0.99
after every environment step, globally."""


def _seed(*parts: Any) -> int:
    return int(cell_key({"parts": list(parts)})[:8], 16)


def _scale(size: int | None, scale: float) -> int | None:
    return None if size is None else max(1, round(size * scale))


def fig9_cells(
    step: AblationStep,
    specs: Sequence[Mapping[str, Any]],
    sizes: Sequence[int],
    noises: Sequence[str],
    *,
    seed: int,
    gamma: float = 0.999,
    n_steps: int | None = None,
) -> list[dict[str, Any]]:
    """Every (MDP, size, labels, with/without) Fig.-9 cell of ``step`` (``n_steps`` overrides the
    learner's step count, for quick runs)."""
    p = step.protocol
    learner = p.learner if n_steps is None else replace(p.learner, n_steps=n_steps)
    return [
        {
            "experiment": "ablation-s7-fig9",
            "version": 1,
            "mdp": dict(spec),
            "size": int(size),
            "labels": noise,
            "include_absorbing": include,
            "seed": int(seed),
            "gamma": float(gamma),
            "without_rule": p.without_rule if not include else None,
            "learner": learner.as_cell(),
            "round_decimals": p.labels.round_decimals,
            "eval_tie_tol": float(p.eval_tie_tol),
        }
        for spec in specs
        for size in sizes
        for noise in noises
        for include in (True, False)
    ]


def _learned_table(
    mdp: MDPArrays, cell: Mapping[str, Any], size: int, include: bool, protocol: Protocol
) -> tuple[np.ndarray, dict[str, float]]:
    name = cell["mdp"].get("name", "")
    noise = str(cell["labels"])
    rng = np.random.default_rng(_seed("dataset", name, size, noise, int(cell["seed"])))
    dataset = make_protocol_dataset(
        mdp,
        size,
        rng,
        noise="stochastic" if noise == "stochastic" else "noiseless",
        include_absorbing=include,
        protocol=protocol,
        gamma=float(cell["gamma"]),
    )
    learner = LearnerSettings(**cell["learner"])
    return learn_advantage(mdp, dataset, learner, seed=_seed("learner", name, size, noise, int(cell["seed"])))


def _protocol_of(cell: Mapping[str, Any]) -> Protocol:
    return replace(
        AUTHORS,
        without_rule=cell.get("without_rule") or AUTHORS.without_rule,
        labels=LabelSettings(round_decimals=cell["round_decimals"]),
    )


def run_fig9_cell(
    mdp: TabularMDP | MDPArrays, evaluator: PolicyEvaluator, cell: Mapping[str, Any]
) -> dict[str, Any]:
    """Learn Â* for one Fig.-9 cell; scaled returns of greedy Â* and Â* as a reward, ``max_a Â*`` per state."""
    arrays = as_tabular_mdp(mdp)
    table, info = _learned_table(
        arrays, cell, int(cell["size"]), bool(cell["include_absorbing"]), _protocol_of(cell)
    )
    tol = float(cell["eval_tie_tol"])
    greedy = evaluator.scaled_return(max_entropy_optimal_policy(table, tol))
    vi = value_iteration(evaluator.transition, table, evaluator.terminal_mask, evaluator.gamma)
    as_reward = evaluator.scaled_return(max_entropy_optimal_policy(vi.q_values, tol))
    return {
        "greedy_advantage": float(greedy),
        "advantage_as_reward": float(as_reward),
        "max_advantage_all_states": np.round(table.max(axis=1), 6).tolist(),
        **info,
    }


def fig10_cells(
    step: AblationStep,
    specs: Sequence[Mapping[str, Any]],
    *,
    seed: int,
    gamma: float = 0.999,
    n_steps: int | None = None,
    budget_scale: float = 1.0,
    pairs_scale: float = 1.0,
) -> list[dict[str, Any]]:
    """Every (MDP, reward) Fig.-10 cell of ``step``; the scales shrink the Q-learning budget and the
    Â* dataset for quick runs."""
    p = step.protocol
    q = p.qlearning
    budget = _scale(q.budget, budget_scale) or 1
    q = replace(q, budget=budget, eval_every=min(q.eval_every, budget))
    learner = p.learner if n_steps is None else replace(p.learner, n_steps=n_steps)
    cells = []
    for spec in specs:
        for reward in FIG10_REWARDS:
            learned = reward == "learned_advantage"
            cells.append(
                {
                    "experiment": "ablation-s7-fig10",
                    "version": 1,
                    "mdp": dict(spec),
                    "reward": reward,
                    "seed": int(seed),
                    "gamma": float(gamma),
                    "qlearning": asdict(replace(q, gamma=gamma)),
                    "advantage": (
                        {
                            "size": _scale(p.fig10_pairs, pairs_scale),
                            "labels": "noiseless",
                            "learner": learner.as_cell(),
                            "round_decimals": p.labels.round_decimals,
                        }
                        if learned
                        else None
                    ),
                }
            )
    return cells


def table_cell(fig10_cell: Mapping[str, Any]) -> dict[str, Any] | None:
    """The cell that learns the Â* a learned-advantage Fig.-10 cell Q-learns on (``None`` for the
    other rewards). Steps that differ only in Q-learning settings share it, so Â* is learned once."""
    adv = fig10_cell.get("advantage")
    if adv is None:
        return None
    keep = ("mdp", "seed", "gamma")
    return {"experiment": "ablation-s7-table", "version": 1, **{k: fig10_cell[k] for k in keep}, **adv}


def run_table_cell(mdp: TabularMDP | MDPArrays, cell: Mapping[str, Any]) -> dict[str, Any]:
    """Learn the Â* of a :func:`table_cell` (absorbing transitions included)."""
    protocol = replace(AUTHORS, labels=LabelSettings(round_decimals=cell["round_decimals"]))
    table, info = _learned_table(as_tabular_mdp(mdp), cell, int(cell["size"]), True, protocol)
    return {"table": table.tolist(), **info}


def with_table(fig10_cell: Mapping[str, Any], table_result: Mapping[str, Any]) -> dict[str, Any]:
    """A learned-advantage Fig.-10 cell carrying its learned table (so the Q-learning cell is
    self-contained and its key changes if the table does)."""
    return {**fig10_cell, "table": table_result["table"]}


def run_fig10_cell(
    mdp: TabularMDP | MDPArrays, evaluator: PolicyEvaluator, cell: Mapping[str, Any]
) -> dict[str, Any]:
    """Q-learn one MDP on one reward; the scaled-return curve under the true reward and its AAC.

    A learned-advantage cell uses ``cell["table"]`` (:func:`with_table`) or learns Â* itself."""
    arrays = as_tabular_mdp(mdp)
    kind = cell["reward"]
    if kind == "true_reward":
        table = np.asarray(evaluator.reward_matrix)
    elif kind == "optimal_advantage":
        table = np.asarray(evaluator.optimal.advantages)
    elif "table" in cell:
        table = np.asarray(cell["table"], dtype=np.float64)
    else:
        spec = table_cell(cell)
        assert spec is not None
        table = np.asarray(run_table_cell(arrays, spec)["table"], dtype=np.float64)
    settings = QLearningSettings(**cell["qlearning"])
    starts = np.flatnonzero(np.asarray(arrays.initial_state_dist) > 0)
    curve = q_learning_curve(
        evaluator.transition,
        table,
        arrays.terminal_mask,
        starts,
        settings,
        evaluator.scaled_return,
        seed=_seed("q", cell["mdp"].get("name", ""), kind, int(cell["seed"])),
    )
    return {
        "aac": curve.aac(),
        "x": curve.x.tolist(),
        "scaled_returns": np.round(curve.scaled_returns, 6).tolist(),
        "final_scaled_return": float(curve.scaled_returns[-1]),
        "n_steps": curve.n_steps,
        "n_episodes": curve.n_episodes,
    }


def _near(values: np.ndarray, inclusive: bool) -> float:
    return float(np.mean(values >= 0.9 if inclusive else values > 0.9))


def summarize_fig9(
    step: AblationStep, cells: Sequence[Mapping[str, Any]], results: Sequence[Mapping[str, Any]]
) -> list[dict[str, Any]]:
    """Per (labels, size): near-optimal fractions with / without, Wilcoxon over MDPs (greedy Â*, Â* as
    reward) and the per-state Wilcoxon of ``|max_a Â*|`` over all states of all MDPs."""
    inclusive = step.protocol.near_optimal_inclusive
    groups: dict[tuple[str, int], dict[bool, dict[str, Mapping[str, Any]]]] = {}
    for c, r in zip(cells, results):
        g = groups.setdefault((str(c["labels"]), int(c["size"])), {True: {}, False: {}})
        g[bool(c["include_absorbing"])][c["mdp"]["name"]] = r
    rows = []
    for (noise, size), arms in sorted(groups.items()):
        names = sorted(arms[True])
        w = [arms[True][n] for n in names]
        wo = [arms[False][n] for n in names]
        row: dict[str, Any] = {"labels": noise, "size": size, "n_mdps": len(names)}
        for use in ("greedy_advantage", "advantage_as_reward"):
            a = np.array([r[use] for r in w])
            b = np.array([r[use] for r in wo])
            test = wilcoxon_paired(a, b)
            row[use] = {
                "near_optimal_with": _near(a, inclusive),
                "near_optimal_without": _near(b, inclusive),
                "with_better": test.n_x_better,
                "without_better": test.n_y_better,
                "p": test.pvalue,
            }
        mw = np.abs(np.concatenate([np.asarray(r["max_advantage_all_states"]) for r in w]))
        mwo = np.abs(np.concatenate([np.asarray(r["max_advantage_all_states"]) for r in wo]))
        t = wilcoxon_paired(mw, mwo)
        row["max_abs_per_state"] = {
            "mean_with": float(mw.mean()),
            "mean_without": float(mwo.mean()),
            "n_states": int(mw.size),
            "p": t.pvalue,
            "with_smaller": t.n_y_better,
        }
        rows.append(row)
    return rows


def summarize_fig10(
    cells: Sequence[Mapping[str, Any]], results: Sequence[Mapping[str, Any]]
) -> dict[str, Any]:
    """Mean AAC per reward, paired Wilcoxon over MDPs, and the measured ordering (slowest first)."""
    by: dict[str, dict[str, float]] = {r: {} for r in FIG10_REWARDS}
    for c, r in zip(cells, results):
        by[c["reward"]][c["mdp"]["name"]] = float(r["aac"])
    names = sorted(by["true_reward"])
    aacs = {k: np.array([by[k][n] for n in names]) for k in FIG10_REWARDS}
    tests = {}
    for a, b in (
        ("true_reward", "learned_advantage"),
        ("optimal_advantage", "learned_advantage"),
        ("true_reward", "optimal_advantage"),
    ):
        t = wilcoxon_paired(aacs[a], aacs[b])
        tests[f"{a}-{b}"] = {"first_larger": t.n_x_better, "first_smaller": t.n_y_better, "p": t.pvalue}
    mean = {k: float(v.mean()) for k, v in aacs.items()}
    order = " > ".join(sorted(mean, key=lambda k: -mean[k]))
    return {"n_mdps": len(names), "aac_mean": mean, "tests": tests, "ordering_slowest_first": order}


# --------------------------------------------------------------------------- Â* learner validation

LEARNER_GRID: dict[str, LearnerSettings] = {
    f"lr{lr:g}-{steps}-{'best' if best else 'last'}": LearnerSettings(
        learning_rate=lr, n_steps=steps, select_best=best, init="zeros"
    )
    for lr in (0.05, 0.5, 2.0)
    for steps in (1000, 3000)
    for best in (True, False)
}
"""The grid the Â* learner's defaults are chosen on (zero initialisation, full-batch Adam)."""


def validation_cells(
    specs: Sequence[Mapping[str, Any]],
    sizes: Sequence[int],
    noises: Sequence[str],
    grid: Mapping[str, LearnerSettings],
    *,
    seed: int,
    gamma: float = 0.999,
) -> dict[str, list[dict[str, Any]]]:
    """Per grid entry, the with-absorbing Fig.-9 cells of our protocol with that learner (one dataset
    per (MDP, size, labels), shared by every entry)."""
    out: dict[str, list[dict[str, Any]]] = {}
    for name, learner in grid.items():
        step = AblationStep(name, name, replace(PROJECT, learner=learner), ("fig9",))
        cells = fig9_cells(step, specs, sizes, noises, seed=seed, gamma=gamma)
        out[name] = [c for c in cells if c["include_absorbing"]]
    return out


def summarize_validation(
    results: Mapping[str, Sequence[Mapping[str, Any]]], reference: str
) -> dict[str, dict[str, Any]]:
    """Per grid entry: near-optimal fractions (> 0.9) of greedy Â* and Â* as a reward, mean
    ``|max_a Â*|`` over all states, mean final loss, and Wilcoxon against ``reference``'s entry."""
    ref = results[reference]
    out = {}
    for name, rows in results.items():
        entry: dict[str, Any] = {"n_cells": len(rows)}
        for use in ("greedy_advantage", "advantage_as_reward"):
            a = np.array([r[use] for r in rows])
            b = np.array([r[use] for r in ref])
            t = wilcoxon_paired(a, b)
            entry[use] = {
                "near_optimal": float(np.mean(a > 0.9)),
                "vs_reference_better": t.n_x_better,
                "vs_reference_worse": t.n_y_better,
                "p": t.pvalue,
            }
        entry["mean_abs_max"] = float(
            np.mean([np.abs(np.asarray(r["max_advantage_all_states"])).mean() for r in rows])
        )
        entry["mean_final_loss"] = float(np.mean([r["final_loss"] for r in rows]))
        out[name] = entry
    return out
