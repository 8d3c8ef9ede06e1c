"""``optimizer="quasi_newton"``: L-BFGS-B on the full batch reaches the optimum the first-order path
approaches, for the low-dimensional models (linear P_Σr on sufficient statistics, β, SF regret)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rlhf.labelers import make_synthetic_dataset
from rlhf.learners import PartialReturnLearner, RegretLearner
from rlhf.learners._pair_statistics import feature_pairs
from rlhf.models import PairBatch
from rlhf.types import as_tabular_mdp


@pytest.fixture(scope="module")
def mdp(mdps):
    return mdps.grid_mdp()


@pytest.fixture(scope="module")
def noisy(mdp):
    """Stochastic (Boltzmann) labels: the optimum is finite and unique."""
    return make_synthetic_dataset(
        mdp, 600, np.random.default_rng(7), label_model="partial_return", noise="stochastic", beta=0.3
    )


@pytest.fixture(scope="module")
def noisy_regret(mdp):
    return make_synthetic_dataset(
        mdp, 600, np.random.default_rng(8), label_model="regret", noise="stochastic", beta=0.3
    )


@pytest.fixture(scope="module")
def policy_set(mdp, mdps):
    return mdps.policy_set(mdp, n_policies=20)


@pytest.mark.parametrize(("chunk", "by_segments"), [(1 << 16, None), (1 << 16, False), (37, False)])
def test_sufficient_statistics_reproduce_the_pairs(mdp, noisy, chunk, by_segments):
    a = as_tabular_mdp(mdp)
    pairs = PairBatch.from_dataset(noisy, a, with_features=True)
    stats = feature_pairs(noisy, a, chunk=chunk, by_segments=by_segments)
    rows, labels = stats.rows, stats.labels
    assert rows.shape[0] < len(pairs) and len(stats) == len(pairs)  # 4-feature sums of short segments repeat
    assert labels.counts is not None and float(labels.counts.sum()) == len(pairs)
    assert float(labels.counts @ labels.label_means) == pytest.approx(float(pairs.labels.sum()))
    w = torch.tensor([0.3, -1.0, 2.0, 0.5], dtype=torch.float64)[: rows.shape[1]]
    z_all = (pairs.first.features.sum(1) - pairs.second.features.sum(1)) @ w
    np.testing.assert_allclose(labels.per_pair(rows @ w).numpy(), z_all.numpy(), rtol=1e-12, atol=1e-12)
    full = torch.nn.functional.binary_cross_entropy_with_logits(z_all, pairs.labels)
    assert float(labels.loss(rows @ w)) == pytest.approx(float(full), rel=1e-12)


def test_linear_partial_return_matches_adam(mdp, noisy):
    adam = PartialReturnLearner(mdp, n_steps=4000, learning_rate=0.05, seed=0).learn(noisy)
    qn = PartialReturnLearner(mdp, optimizer="quasi_newton", n_steps=200, seed=0).learn(noisy)
    assert qn.final_loss_ is not None and adam.final_loss_ is not None
    assert qn.final_loss_ <= adam.final_loss_ + 1e-9
    assert qn.final_loss_ == pytest.approx(adam.final_loss_, abs=1e-6)
    np.testing.assert_allclose(qn.weights, adam.weights, atol=2e-3)
    assert qn.n_steps_done_ < 100
    assert qn.loss(noisy) == pytest.approx(qn.final_loss_, rel=1e-12)


def test_beta_alone_matches_adam(mdp, noisy):
    w = PartialReturnLearner(mdp, optimizer="quasi_newton", n_steps=200).learn(noisy).weights
    kw = dict(beta="fit", fit_reward=False, init_params=w / 2)
    adam = PartialReturnLearner(mdp, n_steps=3000, learning_rate=0.05, **kw).learn(noisy)
    qn = PartialReturnLearner(mdp, optimizer="quasi_newton", n_steps=100, **kw).learn(noisy)
    assert qn.beta == pytest.approx(2.0, rel=1e-4)  # (w / 2) · 2 is the optimum found above
    assert qn.beta == pytest.approx(adam.beta, rel=1e-3)
    assert qn.final_loss_ == pytest.approx(adam.final_loss_, abs=1e-7)


@pytest.mark.parametrize("temperature", [1.0, 0.1])
def test_successor_feature_regret_optimum_adam_cannot_improve(mdp, noisy_regret, policy_set, temperature):
    """Where Ṽ* is a smooth softmax, the quasi-Newton solution is a minimum: Adam started there (best-loss
    selection on) finds nothing lower, and Adam from zeros ends above it."""
    kw = dict(policy_set=policy_set, temperature=temperature)
    qn = RegretLearner(mdp, optimizer="quasi_newton", n_steps=300, **kw).learn(noisy_regret)
    loss, (grad,) = qn.gradients(noisy_regret)
    assert loss == pytest.approx(qn.final_loss_, rel=1e-12)
    assert np.abs(grad).max() < 1e-5
    polish = RegretLearner(mdp, n_steps=300, learning_rate=1e-3, init_params=qn.weights, **kw).learn(
        noisy_regret
    )
    assert polish.final_loss_ >= qn.final_loss_ - 1e-9
    np.testing.assert_allclose(polish.weights, qn.weights, atol=1e-3)
    adam = RegretLearner(mdp, n_steps=2000, learning_rate=0.05, **kw).learn(noisy_regret)
    assert qn.final_loss_ <= adam.final_loss_ + 1e-9


def test_successor_feature_regret_near_max_is_no_worse_than_adam(mdp, noisy_regret, policy_set):
    """At T = 0.001 Ṽ* is almost a max (kinks where the best policy of Π changes): L-BFGS can stop at a
    kink, but still below what Adam reaches from zeros in 4000 steps."""
    adam = RegretLearner(mdp, policy_set=policy_set, n_steps=4000, learning_rate=0.05).learn(noisy_regret)
    qn = RegretLearner(mdp, policy_set=policy_set, optimizer="quasi_newton", n_steps=300).learn(noisy_regret)
    assert qn.final_loss_ <= adam.final_loss_ + 1e-9


def test_autograd_and_analytic_closures_agree(mdp, noisy_regret, policy_set):
    a = RegretLearner(mdp, policy_set=policy_set, optimizer="quasi_newton", n_steps=50).learn(noisy_regret)
    b = RegretLearner(
        mdp, policy_set=policy_set, optimizer="quasi_newton", n_steps=50, gradient="autograd"
    ).learn(noisy_regret)
    np.testing.assert_allclose(a.weights, b.weights, rtol=1e-6, atol=1e-8)


def test_quasi_newton_is_saved_and_counts_its_iterations(mdp, noisy, tmp_path):
    qn = PartialReturnLearner(mdp, optimizer="quasi_newton", n_steps=5).learn(noisy)
    assert qn.n_updates == qn.n_steps_done_ <= 5
    qn.save(tmp_path / "l")
    again = PartialReturnLearner.load(tmp_path / "l", mdp)
    assert again.optimizer_name == "quasi_newton"
    np.testing.assert_array_equal(again.weights, qn.weights)


def test_unknown_optimizer_is_one_clear_error(mdp):
    with pytest.raises(ValueError, match="quasi_newton"):
        PartialReturnLearner(mdp, optimizer="newton")


def test_deterministic_mdps_gather_the_same_realised_features(mdp, noisy):
    """On a deterministic MDP the batch reads φ(s, a, s') as φ̄(s, a); the MDP's own features agree."""
    a = as_tabular_mdp(mdp)
    batch = PairBatch.from_dataset(noisy, a, with_features=True).first
    s, act, s2 = noisy.first.states[:, :-1], noisy.first.actions, noisy.first.states[:, 1:]
    np.testing.assert_array_equal(batch.features.numpy(), a.transition_features(s, act, s2))


def _same_feature_pairs(x, y) -> None:
    torch.testing.assert_close(x.rows, y.rows, rtol=0, atol=0)
    for name in ("label_means", "counts", "preferred_first", "preferred_second", "pair_rows"):
        u, v = getattr(x.labels, name), getattr(y.labels, name)
        assert (u is None) == (v is None), name
        if u is not None:
            assert u.dtype == v.dtype and torch.equal(u, v), name


@pytest.mark.parametrize("label_model", ["partial_return", "regret"])
def test_feature_pairs_by_segments_equal_the_chunked_sums(mdps, label_model):
    """On a deterministic MDP the rows come from Φ of the distinct segments: bit for bit the chunked
    per-pair sums (same rows, order, counts and labels), terminal states included."""
    m = mdps.grid_mdp()
    a = as_tabular_mdp(m)
    data = make_synthetic_dataset(
        m, 2000, np.random.default_rng(11), label_model=label_model, noise="stochastic"
    )
    _same_feature_pairs(
        feature_pairs(data, a, by_segments=True), feature_pairs(data, a, by_segments=False, chunk=97)
    )


def test_feature_pairs_by_segments_need_deterministic_dynamics(mdps):
    m = mdps.grid_mdp(slip=0.2)
    a = as_tabular_mdp(m)
    data = make_synthetic_dataset(
        m, 300, np.random.default_rng(12), label_model="partial_return", noise="stochastic"
    )
    _same_feature_pairs(feature_pairs(data, a), feature_pairs(data, a, by_segments=False))  # falls back
    with pytest.raises(ValueError, match="deterministic"):
        feature_pairs(data, a, by_segments=True)
