"""Why a regret-model r̂ is not near-optimal (thesis Fig. 7): optimisation, ties, or Π coverage.

For one failing cell of the Fig.-7 sweep (an r̂ = φᵀŵ learned with the regret model whose planned
policy has scaled return ≤ 0.9), :func:`diagnose_regret_fit` measures

* **optimisation**: the training loss the learner stopped at against the best loss the *same model*
  reaches along the ray ``c · w_true`` (c from :data:`RAY_SCALES`). If the true reward direction
  fits the labels better than the learned weights, the optimiser failed to find a point the model has.
* **ties**: how many start states the max-entropy policy of ``Q*_{r̂}`` splits over tied actions, and
  whether a single tie-breaking choice (the first optimal action) would have been near-optimal.
* **Π coverage** (successor-feature regret only): ``Ṽ*(s) = max_{π∈Π} V^π(s)`` under the true
  reward against ``V*(s)``, as the fraction of the optimal-minus-random return gap it misses
  (0: Π reaches V* from every start state). Π excludes the true optimal policy by construction, so
  where this gap is large the model's regret of the true reward is wrong and a wrong ŵ can fit the
  labels at least as well as the true one.

:func:`classify` turns the measurements into one cause, checked in that order; an exact-regret failure
that is neither optimisation nor ties is ``"identifiability"`` (the labels do not pin ŵ down).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np
import torch
from numpy.typing import NDArray

from rlhf.datasets import PreferenceDataset
from rlhf.evaluation import PolicyEvaluator
from rlhf.planning import argmax_policy, max_entropy_optimal_policy, value_iteration

__all__ = [
    "RAY_SCALES",
    "Cause",
    "classify",
    "coverage_gap",
    "diagnose_learned_weights",
    "diagnose_regret_fit",
    "diagnose_sweep",
    "loss_along_ray",
]

RAY_SCALES: tuple[float, ...] = (0.125, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0)
Cause = Literal["near_optimal", "optimisation", "ties", "coverage", "identifiability"]


def loss_along_ray(learner: Any, dataset: PreferenceDataset, w: NDArray[np.float64]) -> tuple[float, float]:
    """``(best scale c, its loss)`` of the learner's model at ``c · w`` over :data:`RAY_SCALES`.

    ``learner`` is a linear-feature regret learner (its ``reward_score.weights`` is set, then restored).
    """
    param = learner.reward_score.weights
    saved = param.detach().clone()
    best = (float("nan"), float("inf"))
    try:
        for c in RAY_SCALES:
            with torch.no_grad():
                param.copy_(torch.as_tensor(c * np.asarray(w, dtype=np.float64), dtype=param.dtype))
            loss = float(learner.loss(dataset))
            if loss < best[1]:
                best = (c, loss)
    finally:
        with torch.no_grad():
            param.copy_(saved)
    return best


def coverage_gap(evaluator: PolicyEvaluator, policies: NDArray[np.float64]) -> float:
    """``(J* − Σ_s D0(s) max_{π∈Π} V^π(s)) / (J* − J_random)`` under the true reward (0 = covered)."""
    starts = evaluator.initial_state_dist > 0
    best = np.full(int(starts.sum()), -np.inf)
    for pi in np.asarray(policies, dtype=np.float64):
        best = np.maximum(best, evaluator.values(pi)[starts])
    d0 = evaluator.initial_state_dist[starts]
    covered = float(best @ d0 / d0.sum())
    span = evaluator.optimal_return - evaluator.random_return
    return float((evaluator.optimal_return - covered) / span) if span > 0 else 0.0


def diagnose_regret_fit(
    learner: Any,
    dataset: PreferenceDataset,
    evaluator: PolicyEvaluator,
    true_weights: NDArray[np.float64],
    reward_matrix: NDArray[np.float64],
    policies: NDArray[np.float64] | None,
) -> dict[str, Any]:
    """Measurements of one learned r̂ (``reward_matrix``, from ``learner`` trained on ``dataset``).

    Args:
        policies: ``(P, S, A)`` the successor-feature learner's Π (``None`` for exact regret).
    """
    final_loss = float(learner.loss(dataset))
    scale, ray_loss = loss_along_ray(learner, dataset, true_weights)
    q = value_iteration(
        evaluator.transition, reward_matrix, evaluator.terminal_mask, evaluator.gamma
    ).q_values
    pi = max_entropy_optimal_policy(q, evaluator.tie_tol)
    starts = evaluator.initial_state_dist > 0
    tied = int(np.count_nonzero((pi[starts] > 0).sum(axis=1) > 1))
    return {
        "scaled_return": float(evaluator.scaled_return(pi)),
        "final_loss": final_loss,
        "true_ray_loss": ray_loss,
        "true_ray_scale": scale,
        "tied_start_states": tied,
        "first_action_scaled_return": float(evaluator.scaled_return(argmax_policy(q))),
        "coverage_gap": None if policies is None else coverage_gap(evaluator, policies),
    }


def classify(d: dict[str, Any], tol: float = 0.005, threshold: float = 0.9) -> Cause:
    """One cause per :func:`diagnose_regret_fit` result (see the module docstring)."""
    if d["scaled_return"] > threshold:
        return "near_optimal"
    if d["final_loss"] > d["true_ray_loss"] + tol:
        return "optimisation"
    if d["tied_start_states"] > 0 and d["first_action_scaled_return"] > threshold:
        return "ties"
    return "coverage" if d["coverage_gap"] is not None else "identifiability"


def diagnose_learned_weights(
    mdp: Any,
    dataset: PreferenceDataset,
    evaluator: PolicyEvaluator,
    weights: NDArray[np.float64],
    *,
    method: Literal["successor_features", "exact"],
    policy_set: Any = None,
    gamma: float = 0.999,
) -> dict[str, Any]:
    """:func:`diagnose_regret_fit` of a stored fit: the regret learner is rebuilt at ``weights``
    (the learned ŵ a sweep cell records), so nothing is retrained."""
    from rlhf.learners import ExactRegretLearner, RegretLearner

    w = np.asarray(weights, dtype=np.float64)
    common: dict[str, Any] = {"features": "reward", "init_params": w, "device": "cpu", "gamma": gamma}
    learner: Any
    if method == "exact":
        learner = ExactRegretLearner(mdp, **common)
        policies = None
    else:
        learner = RegretLearner(mdp, policy_set=policy_set, **common)
        policies = np.asarray(learner.policy_set.policies)
    reward = np.asarray(learner.reward_matrix, dtype=np.float64)
    true_w = np.asarray(mdp.reward_weights, dtype=np.float64)
    d = diagnose_regret_fit(learner, dataset, evaluator, true_w, reward, policies)
    d["cause"] = classify(d)
    return d


def diagnose_sweep(
    cells: Sequence[Mapping[str, Any]], results: Sequence[Mapping[str, Any]], domain: Any
) -> dict[str, Any]:
    """Diagnose every regret-model cell of a Fig.-7 sweep whose r̂ is not near-optimal.

    The dataset is redrawn from the cell's seed (:func:`rlhf.experiments.seeds.dataset_seed`), Π is the
    sweep's (:func:`rlhf.experiments.domain.policy_set_for`), ŵ the recorded weights.

    Returns:
        ``{"n_cells", "n_failing", "causes": {cause: count}, "mdps_by_cause": {cause: [names]},
        "failing": [per-cell diagnosis]}``.
    """
    from rlhf.experiments.domain import build_mdp, evaluator_for, policy_set_for
    from rlhf.experiments.seeds import dataset_seed
    from rlhf.labelers import make_synthetic_dataset

    failing: list[dict[str, Any]] = []
    n = 0
    for cell, res in zip(cells, results):
        if cell.get("model") != "regret" or cell.get("features") != "reward":
            continue
        n += 1
        if float(res["scaled_return"]) > 0.9:
            continue
        spec, gamma = cell["mdp"], float(cell["gamma"])
        mdp = build_mdp(domain, spec)
        rng = np.random.default_rng(dataset_seed(spec, cell["size"], cell["labels"], cell["seed"]))
        data = make_synthetic_dataset(
            mdp, int(cell["size"]), rng, label_model="regret", noise=cell["labels"], gamma=gamma
        )
        method: Literal["successor_features", "exact"] = (
            "exact" if cell["method"] == "exact" else "successor_features"
        )
        ps = policy_set_for(domain, spec, gamma) if method == "successor_features" else None
        d = diagnose_learned_weights(
            mdp,
            data,
            evaluator_for(domain, spec, gamma),
            np.asarray(res["weights"]),
            method=method,
            policy_set=ps,
            gamma=gamma,
        )
        failing.append(
            {"mdp": spec.get("name"), "size": cell["size"], "labels": cell["labels"], "method": method, **d}
        )
    causes: dict[str, int] = {}
    mdps: dict[str, list[str]] = {}
    for f in failing:
        causes[f["cause"]] = causes.get(f["cause"], 0) + 1
        names = mdps.setdefault(f["cause"], [])
        if f["mdp"] not in names:
            names.append(f["mdp"])
    return {
        "n_cells": n,
        "n_failing": len(failing),
        "causes": causes,
        "mdps_by_cause": mdps,
        "failing": failing,
    }
