"""Sufficient statistics of a preference dataset (``rlhf.learners._pair_statistics``): known answers
against the pairs themselves, and the learners that train on them against the per-pair autograd path."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from rlhf.datasets import PreferenceDataset
from rlhf.labelers import make_synthetic_dataset
from rlhf.learners import ExactRegretLearner, PartialReturnLearner, RegretLearner
from rlhf.learners._pair_statistics import GATHER_REPEATS, feature_pairs, table_pairs
from rlhf.models import PairBatch
from rlhf.segments import Segments, sample_pairs
from rlhf.types import as_tabular_mdp


def random_dataset(mdp, n: int, seed: int, length: int, repeat: int) -> PreferenceDataset:
    """``n`` sampled pairs (each drawn pair used ``repeat`` times in a row), random soft / hard / tied labels."""
    a = as_tabular_mdp(mdp)
    rng = np.random.default_rng(seed)
    first, second = sample_pairs(
        a.transition,
        n,
        rng,
        length=length,
        start_dist=np.ones(a.n_states) / a.n_states,
        terminal_mask=a.terminal_mask,
    )
    keep = np.repeat(np.arange(n), repeat)[:n]
    labels = rng.choice([0.0, 0.5, 1.0, 0.25], size=n)
    return PreferenceDataset(first[keep], second[keep], labels)


def direct_differences(ds: PreferenceDataset, table: np.ndarray, terminal: np.ndarray) -> np.ndarray:
    """``Σ_t g(σ1, t) − Σ_t g(σ2, t)`` read straight off the segments (absorbing transitions count 0)."""

    def score(seg: Segments) -> np.ndarray:
        s = seg.states[:, :-1]
        return np.where(terminal[s], 0.0, table[s, seg.actions]).sum(axis=1)

    return score(ds.first) - score(ds.second)


dataset_args = st.tuples(
    st.integers(0, 2**16),  # seed
    st.integers(1, 60),  # pairs
    st.integers(1, 4),  # L
    st.integers(1, 3),  # each pair repeated
    st.sampled_from(["random", "chain"]),
)


@settings(max_examples=40, deadline=None)
@given(dataset_args, st.booleans())
def test_table_statistics_give_the_logits_loss_gradient_and_accuracy_of_the_pairs(mdps, args, matrix) -> None:
    seed, n, length, repeat, kind = args
    mdp = mdps.random_mdp(seed % 7) if kind == "random" else mdps.chain_mdp(seed % 5, deterministic=False)
    a = as_tabular_mdp(mdp)
    ds = random_dataset(mdp, n, seed, length, repeat)
    stats = table_pairs(ds, a.n_states, a.n_actions, a.terminal_mask, use_matrix=matrix)
    assert stats.uses_matrix == matrix
    rng = np.random.default_rng(seed + 1)
    table = rng.normal(size=(a.n_states, a.n_actions)) * 3
    expected = direct_differences(ds, table, a.terminal_mask)
    flat = torch.tensor(table.reshape(-1))
    rows = stats.differences(flat)
    assert len(stats) == n and stats.labels.n_rows == rows.shape[0] <= n
    np.testing.assert_allclose(stats.labels.per_pair(rows).numpy(), expected, rtol=1e-12, atol=1e-12)
    labels = torch.tensor(ds.labels)
    z_pairs = torch.tensor(expected)
    full = torch.nn.functional.binary_cross_entropy_with_logits(z_pairs, labels)
    assert float(stats.labels.loss(rows)) == pytest.approx(float(full), rel=1e-12, abs=1e-15)
    # Σ over each row's pairs of (σ(z) − y), pushed back to the table, is Xᵀ(σ(z) − y) of the pairs.
    pairs = PairBatch.from_dataset(ds, a)
    z_direct = pairs.first.mask.new_tensor(expected)
    g_pairs = torch.sigmoid(z_direct) - labels
    table_t = flat.clone().requires_grad_(True)
    zero_absorbing = table_t.reshape(a.n_states, a.n_actions) * torch.tensor(~a.terminal_mask)[:, None]
    d = zero_absorbing.reshape(-1)
    seg1 = (d[pairs.first.observations * a.n_actions + pairs.first.actions]).sum(1)
    seg2 = (d[pairs.second.observations * a.n_actions + pairs.second.actions]).sum(1)
    (grad,) = torch.autograd.grad(((seg1 - seg2) * g_pairs).sum(), table_t)
    back = stats.differences_transpose(stats.labels.residual(rows))
    np.testing.assert_allclose(back.numpy(), grad.numpy(), rtol=1e-10, atol=1e-10)
    decided = ds.labels != 0.5
    if decided.any():
        acc = float(np.mean((expected[decided] > 0) == (ds.labels[decided] > 0.5)))
        assert stats.labels.accuracy(rows) == pytest.approx(acc, abs=1e-12)
    else:
        assert np.isnan(stats.labels.accuracy(rows))


@settings(max_examples=25, deadline=None)
@given(dataset_args, st.sampled_from([1 << 16, 5]))
def test_feature_statistics_give_the_feature_differences_of_the_pairs(mdps, args, chunk) -> None:
    seed, n, length, repeat, kind = args
    mdp = mdps.random_mdp(seed % 7) if kind == "random" else mdps.chain_mdp(seed % 5, deterministic=True)
    a = as_tabular_mdp(mdp)
    ds = random_dataset(mdp, n, seed, length, repeat)
    stats = feature_pairs(ds, a, chunk=chunk)
    pairs = PairBatch.from_dataset(ds, a, with_features=True)
    w = torch.tensor(np.random.default_rng(seed).normal(size=a.n_features))
    z_pairs = (pairs.first.features * pairs.first.mask[..., None]).sum(1) @ w - (
        pairs.second.features * pairs.second.mask[..., None]
    ).sum(1) @ w
    np.testing.assert_allclose(stats.labels.per_pair(stats.rows @ w).numpy(), z_pairs.numpy(), atol=1e-11)
    full = torch.nn.functional.binary_cross_entropy_with_logits(z_pairs, pairs.labels)
    assert float(stats.labels.loss(stats.rows @ w)) == pytest.approx(float(full), rel=1e-11, abs=1e-15)


def test_bad_data_is_refused_as_for_pairs(mdps) -> None:
    mdp = mdps.random_mdp(0)
    a = as_tabular_mdp(mdp)
    ds = random_dataset(mdp, 5, 0, 3, 1)
    bad = PreferenceDataset(ds.first, Segments(ds.second.states + 100, ds.second.actions), ds.labels)
    for build in (
        lambda d: table_pairs(d, a.n_states, a.n_actions, a.terminal_mask),
        lambda d: feature_pairs(d, a),
    ):
        with pytest.raises(ValueError, match="out of range"):
            build(bad)
        with pytest.raises(TypeError, match="first, second and labels"):
            build(object())


@pytest.fixture(scope="module")
def noisy_mdp(mdps):
    return mdps.random_mdp(4, n_states=9, n_actions=3)


@pytest.fixture(scope="module")
def noisy_regret(noisy_mdp):
    return make_synthetic_dataset(
        noisy_mdp, 800, np.random.default_rng(3), label_model="regret", noise="stochastic"
    )


@pytest.fixture(scope="module")
def policy_set(noisy_mdp, mdps):
    return mdps.policy_set(noisy_mdp, n_policies=20)


@pytest.mark.parametrize("features", ["reward", "tabular"])
def test_learners_on_statistics_score_every_pair_as_the_pairs_do(
    noisy_mdp, noisy_regret, policy_set, features
) -> None:
    """Loss, accuracy and the logits a callback sees (statistics, expanded per pair) equal the per-pair
    forward (``model.logits`` of a ``PairBatch``) of every model that trains on statistics."""
    kw = {"features": features, "init_std": 0.7, "seed": 2, "device": "cpu"}
    learners = [
        ExactRegretLearner(noisy_mdp, warm_start="none", **kw),  # logits at the start, no warm start
        RegretLearner(noisy_mdp, policy_set=policy_set, **kw),
        PartialReturnLearner(noisy_mdp, **kw),
    ]
    a = as_tabular_mdp(noisy_mdp)
    for learner in learners:
        pairs = PairBatch.from_dataset(noisy_regret, a, with_features=learner.model.score.uses_features)
        with torch.no_grad():
            logits = learner.model.logits(pairs)
        loss = torch.nn.functional.binary_cross_entropy_with_logits(logits, pairs.labels)
        assert learner.loss(noisy_regret) == pytest.approx(float(loss), rel=1e-11)
        accuracy = learner.accuracy(noisy_regret)
        seen: list[torch.Tensor] = []
        learner.learn(
            noisy_regret, callback=lambda loc, _g, seen=seen: bool(seen.append(loc["logits"].clone()))
        )
        assert len(seen) == 1 and seen[0].shape == (len(noisy_regret),)
        scale = float(logits.abs().max())
        z = seen[0].numpy()
        np.testing.assert_allclose(z, logits.numpy(), rtol=1e-11, atol=1e-12 * scale)
        # the merged rows' accuracy is that of the pairs, on the same logits (ties: equal scores, which
        # the statistics see as exact zeros and the pairs only to round-off, so compare on the former)
        assert accuracy == pytest.approx(np.mean((z > 0) == (noisy_regret.labels > 0.5)), abs=1e-12)


@pytest.mark.parametrize("features", ["reward", "tabular"])
def test_exact_regret_on_statistics_fits_what_the_per_pair_autograd_path_fits(
    noisy_mdp, noisy_regret, features
) -> None:
    """The default exact-regret fit (Adam on the envelope gradient, statistics) and the per-pair autograd
    fit reach the same loss and parameters at the default 500 steps."""
    fits = [
        ExactRegretLearner(noisy_mdp, features=features, gradient=g, seed=0, device="cpu").learn(noisy_regret)
        for g in ("autograd", "auto")
    ]
    assert fits[1].final_loss_ == pytest.approx(fits[0].final_loss_, rel=1e-9)
    np.testing.assert_allclose(fits[1].reward_matrix, fits[0].reward_matrix, rtol=1e-7, atol=1e-9)


def test_exact_regret_quasi_newton_reaches_the_optimum_adam_approaches(noisy_mdp, noisy_regret) -> None:
    """L-BFGS on the envelope gradient ends no higher than long Adam runs, and Adam started at its
    solution finds nothing lower (stochastic labels: a finite optimum)."""
    qn = ExactRegretLearner(noisy_mdp, optimizer="quasi_newton", n_steps=200, device="cpu").learn(
        noisy_regret
    )
    adam = ExactRegretLearner(noisy_mdp, n_steps=3000, learning_rate=0.05, device="cpu").learn(noisy_regret)
    assert qn.n_steps_done_ < 200
    assert qn.final_loss_ <= adam.final_loss_ + 1e-7
    np.testing.assert_allclose(qn.weights, adam.weights, atol=5e-3 * np.abs(qn.weights).max())
    polish = ExactRegretLearner(
        noisy_mdp, n_steps=300, learning_rate=1e-3, init_params=qn.weights, device="cpu"
    ).learn(noisy_regret)
    assert polish.final_loss_ >= qn.final_loss_ - 1e-9
    assert qn.loss(noisy_regret) == pytest.approx(qn.final_loss_, rel=1e-12)


def test_the_default_gathers_only_where_pairs_repeat_segments(mdps) -> None:
    """``R ≥ GATHER_REPEATS · U`` distinct pairs per distinct segment: segment gathers; fewer: the matrix."""
    mdp = mdps.chain_mdp(0, deterministic=True)
    a = as_tabular_mdp(mdp)
    for n in (2, 3000):
        ds = make_synthetic_dataset(mdp, n, np.random.default_rng(0), length=1)
        stats = table_pairs(ds, a.n_states, a.n_actions, a.terminal_mask)
        assert stats.uses_matrix == (int(stats.first.shape[0]) < GATHER_REPEATS * stats.n_segments)
        assert stats.uses_matrix == (n == 2)
