"""The cells of ``absorbing`` / ``advantage-vs-reward`` / ``shaping`` under a named protocol.

``--protocol project`` keeps the commands' own cells (and their keys, so old run folders resume);
``--protocol authors`` adds ``"protocol": "authors"`` to each cell and runs it here, with the rules of
:data:`~rlhf.experiments.protocols.AUTHORS`: the authors' without-rule, learner and label rounding,
greedy policies uniform over *exactly* equal maxima, and Q-learning by
:func:`~rlhf.experiments.protocol_qlearning.q_learning_curve` (first-index argmax, 1601 episodes
evaluated every 20, A* Q-learned too). The result dicts have the keys of the project's cells, plus
``max_advantage_all_states`` (the authors' Fig.-8 statistic is per state over all states, terminal
ones included: :func:`per_state_max_test`).

The MDP and its evaluator come from the caller; nothing here imports the delivery domain.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from rlhf.evaluation import PolicyEvaluator
from rlhf.experiments.domain import EnvironmentDomain, ExperimentDomain, build_mdp, evaluator_for
from rlhf.experiments.protocol_qlearning import q_learning_curve
from rlhf.experiments.protocols import (
    LearnerSettings,
    Protocol,
    QLearningSettings,
    learn_advantage,
    make_protocol_dataset,
    protocol_by_name,
)
from rlhf.experiments.runner import cell_key
from rlhf.experiments.stats import wilcoxon_paired
from rlhf.planning import max_entropy_optimal_policy
from rlhf.types import MDPArrays, TabularMDP, as_tabular_mdp
from rlhf.wrappers import shift_advantage

__all__ = [
    "SHAPING_PROJECT_KEYS",
    "per_state_max_test",
    "protocol_advantage_table",
    "run_advantage_cell_any",
    "run_protocol_advantage_cell",
    "run_protocol_shaping_cell",
    "run_shaping_cell_any",
    "with_protocol",
]

SHAPING_PROJECT_KEYS: tuple[str, ...] = (
    "total_timesteps",
    "eval_freq",
    "max_episode_steps",
    "learning_rate",
    "exploration_initial_eps",
)
"""Q-learning keys of a project ``shaping`` cell that a protocol's :class:`QLearningSettings` replaces."""


def with_protocol(
    cell: Mapping[str, Any], name: str, *, n_steps: int | None = None, advantage_size: int | None = None
) -> dict[str, Any]:
    """``cell`` (an advantage or shaping cell of the project's commands) under protocol ``name``.

    ``"project"`` returns the cell unchanged (its key, hence old run folders, stay valid). Another
    protocol adds ``"protocol"``, replaces the learner settings by the protocol's (``n_steps``
    overriding its step count) and, for a shaping cell, the Q-learning keys by the protocol's
    settings and the Â* dataset size by ``advantage_size`` (default the protocol's ``fig10_pairs``).
    """
    from dataclasses import asdict, replace

    if name == "project":
        return dict(cell)
    p = protocol_by_name(name)
    learner = (p.learner if n_steps is None else replace(p.learner, n_steps=int(n_steps))).as_cell()
    out = {**cell, "protocol": name}
    if "learner" in cell:
        out["learner"] = learner
    if "reward" in cell:
        for k in SHAPING_PROJECT_KEYS:
            out.pop(k, None)
        out["qlearning"] = asdict(replace(p.qlearning, gamma=float(cell["gamma"])))
        if cell.get("advantage") is not None:
            size = p.fig10_pairs if advantage_size is None else int(advantage_size)
            out["advantage"] = {**cell["advantage"], "learner": learner, "size": size}
    return out


def _seed(*parts: Any) -> int:
    return int(cell_key({"parts": list(parts)})[:8], 16)


def _protocol(cell: Mapping[str, Any]) -> Protocol:
    return protocol_by_name(str(cell["protocol"]))


def protocol_advantage_table(
    mdp: TabularMDP | MDPArrays,
    protocol: Protocol,
    *,
    name: str,
    size: int,
    labels: str,
    include_absorbing: bool,
    seed: int,
    gamma: float,
    learner: LearnerSettings | None = None,
) -> tuple[NDArray[np.float64], dict[str, Any]]:
    """Draw ``size`` pairs under ``protocol`` and learn Â* with ``learner`` (default: the protocol's) (seeded by name/size/labels/seed,
    so the with and without arms of one MDP and size share the learner seed)."""
    arrays = as_tabular_mdp(mdp)
    t0 = time.perf_counter()
    dataset = make_protocol_dataset(
        arrays,
        size,
        np.random.default_rng(_seed("dataset", name, size, labels, seed)),
        noise="stochastic" if labels == "stochastic" else "noiseless",
        include_absorbing=include_absorbing,
        protocol=protocol,
        gamma=gamma,
    )
    t1 = time.perf_counter()
    table, fit = learn_advantage(
        arrays,
        dataset,
        protocol.learner if learner is None else learner,
        seed=_seed("learner", name, size, labels, seed),
    )
    term = np.asarray(arrays.terminal_mask, dtype=bool)
    absorbing = dataset.first.has_absorbing(term) | dataset.second.has_absorbing(term)
    info: dict[str, Any] = {
        "dataset_seconds": t1 - t0,
        "train_seconds": time.perf_counter() - t1,
        "fraction_pairs_with_absorbing": float(absorbing.mean()) if absorbing.size else 0.0,
        **fit,
    }
    return table, info


def _score(evaluator: PolicyEvaluator, table: NDArray[np.float64], tol: float) -> dict[str, float]:
    def planned(reward: NDArray[np.float64]) -> NDArray[np.float64]:
        from rlhf.planning import value_iteration

        vi = value_iteration(evaluator.transition, reward, evaluator.terminal_mask, evaluator.gamma)
        return max_entropy_optimal_policy(vi.q_values, tol)

    return {
        "greedy_advantage": float(evaluator.scaled_return(max_entropy_optimal_policy(table, tol))),
        "advantage_as_reward": float(evaluator.scaled_return(planned(table))),
        "shifted_advantage_as_reward": float(evaluator.scaled_return(planned(shift_advantage(table)))),
    }


def run_protocol_advantage_cell(
    mdp: TabularMDP | MDPArrays, evaluator: PolicyEvaluator, cell: Mapping[str, Any]
) -> dict[str, Any]:
    """An advantage cell (``absorbing`` / ``advantage-vs-reward``) under ``cell["protocol"]``."""
    protocol = _protocol(cell)
    arrays = as_tabular_mdp(mdp)
    table, info = protocol_advantage_table(
        arrays,
        protocol,
        name=str(cell["mdp"].get("name", "")),
        size=int(cell["size"]),
        labels=str(cell["labels"]),
        include_absorbing=bool(cell["include_absorbing"]),
        seed=int(cell["seed"]),
        gamma=float(cell["gamma"]),
        learner=LearnerSettings(**cell["learner"]) if "learner" in cell else None,
    )
    t0 = time.perf_counter()
    result: dict[str, Any] = _score(evaluator, table, protocol.eval_tie_tol)
    maxes_all = table.max(axis=1)
    maxes = maxes_all[np.asarray(arrays.initial_state_dist) > 0]
    result.update(
        {
            "max_advantage": np.round(maxes, 6).tolist(),
            "max_advantage_all_states": np.round(maxes_all, 6).tolist(),
            "max_advantage_mean": float(maxes.mean()),
            "max_advantage_mean_abs": float(np.abs(maxes).mean()),
            "max_advantage_median": float(np.median(maxes)),
            "n_states": int(table.shape[0]),
            "eval_seconds": time.perf_counter() - t0,
            **info,
        }
    )
    return result


def per_state_max_test(
    with_results: Sequence[Mapping[str, Any]], without_results: Sequence[Mapping[str, Any]]
) -> dict[str, Any]:
    """The authors' Fig.-8 statistic: a Wilcoxon test of ``|max_a Â*|`` with vs without, paired per
    state over every state of every cell (terminal states included; their zero differences drop out)."""
    key = "max_advantage_all_states"
    w = np.abs(np.concatenate([np.asarray(r[key], dtype=np.float64) for r in with_results]))
    wo = np.abs(np.concatenate([np.asarray(r[key], dtype=np.float64) for r in without_results]))
    t = wilcoxon_paired(w, wo)
    return {
        "n_states": int(w.size),
        "mean_with": float(w.mean()),
        "mean_without": float(wo.mean()),
        **t.as_dict(),
    }


def run_protocol_shaping_cell(
    mdp: TabularMDP | MDPArrays, evaluator: PolicyEvaluator, cell: Mapping[str, Any]
) -> dict[str, Any]:
    """A ``shaping`` cell under ``cell["protocol"]``: Q-learn on r, A*_r, Â*_r or shifted Â*_r with the
    protocol's :class:`~rlhf.experiments.protocols.QLearningSettings` (Â* from ``protocol.fig10_pairs``
    noiseless pairs unless the cell's ``advantage.size`` says otherwise)."""
    protocol = _protocol(cell)
    arrays = as_tabular_mdp(mdp)
    kind = str(cell["reward"])
    info: dict[str, Any] = {}
    if kind == "true_reward":
        table = np.asarray(evaluator.reward_matrix)
    elif kind == "optimal_advantage":
        table = np.asarray(evaluator.optimal.advantages)
    else:
        adv = cell["advantage"]
        table, info = protocol_advantage_table(
            arrays,
            protocol,
            name=str(cell["mdp"].get("name", "")),
            size=int(adv["size"]),
            labels=str(adv["labels"]),
            include_absorbing=True,
            seed=int(cell["seed"]),
            gamma=float(cell["gamma"]),
            learner=LearnerSettings(**adv["learner"]) if "learner" in adv else None,
        )
        if kind == "shifted_learned_advantage":
            table = shift_advantage(table)
    settings = (
        QLearningSettings(**cell["qlearning"])
        if "qlearning" in cell
        else replace(protocol.qlearning, gamma=float(cell["gamma"]))
    )
    t0 = time.perf_counter()
    curve = q_learning_curve(
        evaluator.transition,
        table,
        arrays.terminal_mask,
        np.flatnonzero(np.asarray(arrays.initial_state_dist) > 0),
        settings,
        evaluator.scaled_return,
        seed=_seed("q", cell["mdp"].get("name", ""), kind, int(cell["run"]), int(cell["seed"])),
    )
    result: dict[str, Any] = {
        "timesteps": curve.x.tolist(),
        "x_unit": settings.budget_unit,
        "scaled_returns": np.round(curve.scaled_returns, 6).tolist(),
        "aac": curve.aac(),
        "final_scaled_return": float(curve.scaled_returns[-1]),
        "episodes": curve.n_episodes,
        "env_steps": curve.n_steps,
        "q_seconds": time.perf_counter() - t0,
    }
    if kind != "true_reward":
        result["reward_max_mean"] = float(table.max(axis=1)[np.asarray(arrays.initial_state_dist) > 0].mean())
    result.update(info)
    return result


def run_advantage_cell_any(cell: Mapping[str, Any], domain: ExperimentDomain) -> dict[str, Any]:
    """:func:`rlhf.experiments.advantage_cells.run_advantage_cell`, or this module's runner for a cell
    under another protocol (:func:`with_protocol`)."""
    from rlhf.experiments.advantage_cells import run_advantage_cell

    if "protocol" not in cell:
        return run_advantage_cell(cell, domain)
    spec = cell["mdp"]
    return run_protocol_advantage_cell(
        build_mdp(domain, spec), evaluator_for(domain, spec, float(cell["gamma"])), cell
    )


def run_shaping_cell_any(cell: Mapping[str, Any], domain: EnvironmentDomain) -> dict[str, Any]:
    """:func:`rlhf.experiments.shaping.run_shaping_cell`, or :func:`run_protocol_shaping_cell` for a
    cell under another protocol."""
    from rlhf.experiments.shaping import run_shaping_cell

    if "protocol" not in cell:
        return run_shaping_cell(cell, domain)
    spec = cell["mdp"]
    return run_protocol_shaping_cell(
        build_mdp(domain, spec), evaluator_for(domain, spec, float(cell["gamma"])), cell
    )
