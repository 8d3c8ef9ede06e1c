"""The likelihood analysis (thesis Tables 1–2): the loss, the β fit, cross-validation, on hand-made data.
The command (``python train.py likelihood``) on the human data is tested in ``tests/test_cmd_likelihood.py``."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.special import expit

from rlhf.labelers import SegmentStatistics, make_synthetic_dataset
from rlhf.likelihood import (
    UNINFORMED_LOSS,
    cross_entropy,
    cross_validate,
    fit_beta,
    fold_indices,
    likelihood_analysis,
    pairwise_cross_entropy,
)

# ----------------------------------------------------------------------------- the loss and the fit


def test_cross_entropy_is_exact_in_log_space() -> None:
    assert cross_entropy(np.zeros(3), np.array([0.0, 0.5, 1.0])) == pytest.approx(math.log(2))
    # A confident mistake costs its full logit (no clipping at 1e-12 ≈ 27.6 nats).
    np.testing.assert_allclose(
        pairwise_cross_entropy(np.array([-1000.0, 60.0]), np.array([1.0, 0.0])), [1000.0, 60.0]
    )
    z = np.array([-3.0, 0.2, 4.0])
    mu = np.array([0.3, 1.0, 0.0])
    direct = -(mu * np.log(expit(z)) + (1 - mu) * np.log(expit(-z)))
    np.testing.assert_allclose(pairwise_cross_entropy(z, mu), direct, rtol=1e-12)


def test_fit_beta_recovers_the_scale() -> None:
    rng = np.random.default_rng(0)
    delta = rng.normal(0, 3, 20_000)
    labels = (rng.random(delta.size) < expit(0.8 * delta)).astype(float)
    beta = fit_beta(delta, labels)
    assert beta == pytest.approx(0.8, abs=0.04)
    # Stationary point of the likelihood, and a minimum.
    assert np.mean(delta * (expit(beta * delta) - labels)) == pytest.approx(0.0, abs=1e-9)
    best = cross_entropy(beta * delta, labels)
    assert best < cross_entropy((beta + 0.01) * delta, labels)
    assert best < cross_entropy((beta - 0.01) * delta, labels)
    # β ∈ ℝ: flipped labels give a negative β; no information gives 0; separable data hit the bound.
    assert fit_beta(delta, 1 - labels) == pytest.approx(-beta, rel=1e-9)
    assert fit_beta(np.zeros(5), np.ones(5)) == 0.0
    assert fit_beta(np.array([1.0, -1.0]), np.array([1.0, 0.0]), beta_bound=50) == 50
    with pytest.raises(ValueError, match="same shape"):
        fit_beta(np.zeros(3), np.zeros(2))
    with pytest.raises(ValueError, match="finite"):
        fit_beta(np.array([np.inf]), np.array([1.0]))


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    beta=st.floats(-2.0, 2.0),
    soft=st.booleans(),
)
def test_fit_beta_minimises_the_loss(seed: int, beta: float, soft: bool) -> None:
    rng = np.random.default_rng(seed)
    delta = rng.integers(-10, 11, 200).astype(float)
    p = expit(beta * delta)
    labels = np.round(p * 4) / 4 if soft else (rng.random(200) < p).astype(float)
    b = fit_beta(delta, labels)
    loss = cross_entropy(b * delta, labels)
    for other in (b - 1e-3, b + 1e-3, 0.0):
        assert loss <= cross_entropy(other * delta, labels) + 1e-12


def test_folds_partition_and_are_seeded() -> None:
    f1 = fold_indices(103, 10, np.random.default_rng(4))
    f2 = fold_indices(103, 10, np.random.default_rng(4))
    assert all(np.array_equal(a, b) for a, b in zip(f1, f2))
    assert sorted(np.concatenate(f1).tolist()) == list(range(103))
    assert {len(f) for f in f1} == {10, 11}
    with pytest.raises(ValueError, match="at least 2"):
        fold_indices(10, 1, np.random.default_rng(0))
    with pytest.raises(ValueError, match="cannot split 3 pairs into 10 folds"):
        fold_indices(3, 10, np.random.default_rng(0))


def test_cross_validation_holds_out_every_pair_once() -> None:
    rng = np.random.default_rng(1)
    delta = rng.normal(0, 2, 500)
    labels = (rng.random(500) < expit(delta)).astype(float)
    folds = fold_indices(500, 5, rng)
    cv = cross_validate(delta, labels, folds)
    manual = []
    for test in folds:
        train_mask = np.ones(500, bool)
        train_mask[test] = False
        b = fit_beta(delta[train_mask], labels[train_mask])
        manual.append(pairwise_cross_entropy(b * delta[test], labels[test]))
    assert cv.loss == pytest.approx(np.concatenate(manual).mean(), rel=1e-12)
    assert len(cv.fold_betas) == 5 and cv.train_loss <= cv.loss + 0.01
    with pytest.raises(ValueError, match="partition"):
        cross_validate(delta, labels, folds[:-1])


def test_swapping_pairs_changes_nothing(mdps) -> None:
    mdp = mdps.grid_mdp()
    d = make_synthetic_dataset(mdp, 600, np.random.default_rng(3), noise="stochastic", beta=0.5, gamma=1.0)
    stats = SegmentStatistics.from_mdp(mdp, gamma=1.0)
    a = likelihood_analysis(d, stats, np.random.default_rng(0))
    b = likelihood_analysis(d.swapped(), stats, np.random.default_rng(0))
    assert a.partial_return == pytest.approx(b.partial_return, rel=1e-9)
    assert a.regret == pytest.approx(b.regret, rel=1e-9)
    assert a.uninformed == UNINFORMED_LOSS
    # Regret-generated labels are explained better by the regret model; its β near the true 0.5.
    assert a.regret < a.partial_return < UNINFORMED_LOSS
    assert a.beta_regret == pytest.approx(0.5, abs=0.15)
