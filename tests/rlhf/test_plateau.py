"""Fig.-7 plateau diagnosis (rlhf.experiments.plateau)."""

from __future__ import annotations

import numpy as np
import pytest

from rlhf.evaluation import PolicyEvaluator
from rlhf.experiments.plateau import classify, coverage_gap, diagnose_regret_fit, loss_along_ray
from rlhf.labelers import make_synthetic_dataset
from rlhf.planning import uniform_random_policy


def _base(**kw):
    d = {
        "scaled_return": 0.2,
        "final_loss": 0.30,
        "true_ray_loss": 0.10,
        "tied_start_states": 0,
        "first_action_scaled_return": 0.2,
        "coverage_gap": 0.4,
    }
    d.update(kw)
    return d


def test_classify_known_answers():
    assert classify(_base(scaled_return=0.95)) == "near_optimal"
    assert classify(_base()) == "optimisation"
    assert classify(_base(final_loss=0.1, tied_start_states=2, first_action_scaled_return=1.0)) == "ties"
    assert classify(_base(final_loss=0.1)) == "coverage"
    assert classify(_base(final_loss=0.1, coverage_gap=None)) == "identifiability"


def test_coverage_gap_zero_with_the_optimal_policy_one_with_uniform(mdps):
    m = mdps.grid_mdp()
    ev = PolicyEvaluator.from_mdp(m)
    assert coverage_gap(ev, ev.optimal_policy[None]) == pytest.approx(0.0, abs=1e-9)
    uni = uniform_random_policy(m.n_states, m.n_actions)
    assert coverage_gap(ev, uni[None]) == pytest.approx(1.0)


def test_diagnose_exact_regret_fit_and_ray_restores_weights(mdps):
    from rlhf.learners import ExactRegretLearner

    m = mdps.grid_mdp()
    ev = PolicyEvaluator.from_mdp(m)
    data = make_synthetic_dataset(m, 300, np.random.default_rng(0))
    learner = ExactRegretLearner(m, features="reward", n_steps=50, seed=0, device="cpu")
    learner.learn(data)
    before = learner.weights
    c, loss = loss_along_ray(learner, data, np.asarray(m.reward_weights))
    assert np.array_equal(learner.weights, before)
    assert np.isfinite(loss) and c > 0
    d = diagnose_regret_fit(learner, data, ev, np.asarray(m.reward_weights), learner.reward_matrix, None)
    assert d["coverage_gap"] is None and d["final_loss"] == pytest.approx(float(learner.loss(data)))
    assert classify(d) in ("near_optimal", "optimisation", "ties", "identifiability")


def test_diagnose_learned_weights_rebuilds_the_fit(mdps):
    from rlhf.experiments.plateau import diagnose_learned_weights

    m = mdps.grid_mdp()
    ev = PolicyEvaluator.from_mdp(m)
    data = make_synthetic_dataset(m, 200, np.random.default_rng(1))
    w = np.asarray(m.reward_weights)
    d = diagnose_learned_weights(m, data, ev, w, method="exact")
    # At the true weights the policy is optimal and the ray contains the fit itself (c = 1).
    assert d["cause"] == "near_optimal" and d["true_ray_loss"] <= d["final_loss"] + 1e-12
    d2 = diagnose_learned_weights(m, data, ev, -w, method="successor_features")
    assert d2["scaled_return"] < 0.9 and d2["cause"] == "optimisation"
    assert 0.0 <= d2["coverage_gap"] <= 1.0
