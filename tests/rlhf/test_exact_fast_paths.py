"""The exact regret learner's cheap paths (rlhf.learners.exact_regret, _exact_step, _second_order):
the linearised design, the bounded Newton fit of a warm-start round, and the fused full-batch step —
known answers against the generic statistics path, scipy and the exact model."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize as so
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from rlhf.labelers import make_synthetic_dataset
from rlhf.learners import ExactRegretLearner, PreferenceLearner, RegretLearner, _second_order
from rlhf.learners import exact_regret as exact_regret_module
from rlhf.learners._exact_step import (
    INTERLEAVE_MIN_ROWS,
    ExactStatisticsLabels,
    ExactStatisticsVJP,
    extra_rows,
    fast_statistics,
    interleaved_order,
    log_of_products,
    merge_reversed,
)
from rlhf.learners._gradients import analytic_gradient, loss_and_gradients
from rlhf.learners._pair_statistics import GroupedLabels, TablePairs
from rlhf.learners._second_order import DenseDesign, PairDesign, fit_logistic_newton
from rlhf.learners.exact_regret import linearised_design, linearised_pairs
from rlhf.successor_features import PolicySet


@pytest.fixture(scope="module")
def case(mdps):
    """Many stochastic pairs on a small MDP: R ≥ 4U, so the statistics gather segment scores."""
    m = mdps.random_mdp(3)
    data = make_synthetic_dataset(
        m, 3000, np.random.default_rng(3), label_model="regret", noise="stochastic", gamma=0.99
    )
    return m, data


def _learner(m, **kw):
    return ExactRegretLearner(m, gamma=0.99, seed=0, device="cpu", **kw)


def _stats(learner, data) -> TablePairs:
    stats = learner._data(data, fit=True)
    assert isinstance(stats, TablePairs)
    return stats


def _planned_at_zero(case) -> tuple[TablePairs, torch.Tensor]:
    """The case's statistics and the linearised advantage basis of the policy planned at w = 0."""
    m, data = case
    learner = _learner(m, warm_start="none")
    stats = _stats(learner, data)
    score = learner.model.score
    with torch.no_grad():
        stats.differences(score.flat_score_table())
    return stats, score.linearised_advantage(score.optimal_actions)


@settings(max_examples=40, deadline=None)
@given(
    z=st.lists(st.floats(-800, 800, allow_nan=False), min_size=1, max_size=30),
    seed=st.integers(0, 2**16),
    merged=st.booleans(),
)
def test_fast_labels_equal_grouped_labels(z, seed, merged):
    rng = np.random.default_rng(seed)
    n = len(z)
    rows = np.arange(n) if not merged else np.concatenate([np.arange(n), rng.integers(0, n, size=n)])
    labels = rng.choice([0.0, 0.5, 1.0, 0.3], size=rows.size)
    base = GroupedLabels.from_rows(rows, labels, "cpu")
    fast = ExactStatisticsLabels.from_labels(base)
    zt = torch.tensor(z, dtype=torch.float64)
    want = float(base.loss(zt))
    assert float(fast.loss(zt)) == pytest.approx(want, rel=1e-12, abs=1e-15 * (1 + float(zt.abs().max())))
    torch.testing.assert_close(fast.residual(zt), base.residual(zt), rtol=1e-12, atol=1e-15)
    assert fast.accuracy(zt) == base.accuracy(zt) or np.isnan(base.accuracy(zt))
    torch.testing.assert_close(fast.per_pair(zt), base.per_pair(zt))


@settings(max_examples=60, deadline=None)
@given(
    m=st.lists(st.floats(0.5, 1.0), min_size=1, max_size=200),
    chunk=st.sampled_from([1, 2, 7, 512]),
)
def test_log_of_products_is_the_sum_of_logs(m, chunk):
    x = torch.tensor(m, dtype=torch.float64)
    want = float(torch.log(x).sum())
    assert float(log_of_products(x, chunk)) == pytest.approx(want, rel=1e-13, abs=1e-13)


def test_log_of_products_does_not_underflow_and_keeps_nan():
    x = torch.full((100_003,), 0.5, dtype=torch.float64)  # 0.5 ** 100003 underflows as one product
    assert float(log_of_products(x)) == pytest.approx(100_003 * np.log(0.5), rel=1e-13)
    x[5] = float("nan")
    assert np.isnan(float(log_of_products(x)))


def test_extra_rows_repeat_each_row_once_per_further_pair():
    c = torch.tensor([1.0, 3.0, 1.0, 2.0], dtype=torch.float64)
    assert extra_rows(c, "cpu").tolist() == [1, 1, 3]
    assert extra_rows(None, "cpu").numel() == 0
    assert extra_rows(torch.tensor([1.0, 1.5], dtype=torch.float64), "cpu") is None
    assert extra_rows(torch.tensor([0.0, 2.0], dtype=torch.float64), "cpu") is None


def test_fast_labels_with_fractional_counts_sum_the_logs():
    """Counts that are not whole numbers (not made by the builders) take the per-row logs: same loss."""
    base = GroupedLabels(
        torch.tensor([0.2, 0.9, 0.5], dtype=torch.float64), torch.tensor([1.5, 2.0, 0.25], dtype=torch.float64),
        torch.tensor([0.0, 2.0, 0.0], dtype=torch.float64), torch.tensor([1.5, 0.0, 0.0], dtype=torch.float64),
        torch.tensor([0, 1, 2], dtype=torch.int32), 4,
    )  # fmt: skip
    fast = ExactStatisticsLabels.from_labels(base)
    assert fast.extra_rows is None
    z = torch.tensor([0.3, -2.0, 40.0], dtype=torch.float64)
    assert float(fast.loss(z)) == pytest.approx(float(base.loss(z)), rel=1e-12)


def test_pair_design_products_equal_the_dense_matrix(monkeypatch):
    rng = np.random.default_rng(5)
    segs = torch.tensor(rng.normal(size=(11, 3)), dtype=torch.float64)
    first = torch.tensor(rng.integers(0, 11, size=50), dtype=torch.int32)
    second = torch.tensor(rng.integers(0, 11, size=50), dtype=torch.int32)
    pairs = PairDesign(segs, first, second)
    dense = DenseDesign(segs[first.long()] - segs[second.long()])
    torch.testing.assert_close(pairs.dense(), dense.matrix, rtol=0, atol=0)
    w = torch.tensor(rng.normal(size=3), dtype=torch.float64)
    r = torch.tensor(rng.normal(size=50), dtype=torch.float64)
    h = torch.tensor(rng.random(50), dtype=torch.float64)
    want_gram = dense.matrix.T @ (dense.matrix * h[:, None])
    for block in (7, 50, 1 << 16):  # blocks that do and do not divide the rows
        monkeypatch.setattr(_second_order, "GRAM_CHUNK", block)
        for design in (pairs, dense):
            torch.testing.assert_close(design.mv(w), dense.matrix @ w, rtol=1e-13, atol=1e-13)
            torch.testing.assert_close(design.rmv(r), dense.matrix.T @ r, rtol=1e-13, atol=1e-13)
            torch.testing.assert_close(design.gram(h), want_gram, rtol=1e-13, atol=1e-13)


def test_newton_on_the_pair_design_equals_newton_on_the_matrix(case):
    stats, basis = _planned_at_zero(case)
    w0 = torch.zeros(4, dtype=torch.float64)
    kw = dict(scale=1.0, weight_decay=0.01, max_iter=3)
    a = fit_logistic_newton(linearised_pairs(stats, basis), stats.labels, w0, **kw)
    b = fit_logistic_newton(linearised_design(stats, basis), stats.labels, w0, **kw)
    assert a.n_iter == b.n_iter and a.loss == pytest.approx(b.loss, rel=1e-12)
    torch.testing.assert_close(a.weights, b.weights, rtol=1e-10, atol=1e-12)


def test_fast_step_equals_the_generic_statistics_step(case):
    m, data = case
    learner = _learner(m, warm_start="none", init_params=np.random.default_rng(0).normal(size=4))
    stats = _stats(learner, data)
    assert not stats.uses_matrix
    fast = fast_statistics(stats, min_rows=0)  # interleaved
    generic = analytic_gradient(learner.model.score, stats)
    assert generic is not None
    kw = dict(beta=None, weight_decay=0.01, fit_score=True, fit_beta=True)
    with torch.no_grad():
        la, za, ga = loss_and_gradients(learner.model, generic, stats.labels, None, **kw)
        fast_vjp = ExactStatisticsVJP(learner.model.score, fast)
        lb, zb, gb = loss_and_gradients(learner.model, fast_vjp, fast.labels, None, **kw)
    assert float(lb) == pytest.approx(float(la), rel=1e-13)
    assert len(zb) < len(za)  # reversed pairs merged
    torch.testing.assert_close(fast.labels.per_pair(zb), stats.labels.per_pair(za), rtol=1e-13, atol=1e-13)
    assert fast.labels.accuracy(zb) == stats.labels.accuracy(za)
    for x, y in zip(gb, ga):
        torch.testing.assert_close(x, y, rtol=1e-11, atol=1e-13)
    z_before = zb.clone()
    with torch.no_grad():  # the buffers reused by a second step give that step's numbers again
        lc, zc, gc = loss_and_gradients(learner.model, fast_vjp, fast.labels, None, **kw)
    assert float(lc) == float(lb)
    assert torch.equal(zc, zb) and torch.equal(zb, z_before)
    for x, y in zip(gc, gb):
        torch.testing.assert_close(x, y, rtol=0, atol=0)


@given(n=st.integers(1, 3000), k=st.integers(1, 100))
def test_interleaved_order_is_a_permutation_of_far_apart_rows(n, k):
    order = interleaved_order(n, k).numpy()
    np.testing.assert_array_equal(np.sort(order), np.arange(n))
    m = -(-n // k)  # rows 0, m, 2m, …, then 1, m + 1, …: consecutive rows m apart within a residue
    np.testing.assert_array_equal(order, sorted(range(n), key=lambda i: (i % m, i // m)))


def test_fast_statistics_keeps_every_pair_its_row(case):
    m, data = case
    stats = _stats(_learner(m, warm_start="none"), data)
    fast = fast_statistics(stats, min_rows=0)  # reversed pairs merged, interleaved
    old, new = stats.labels, fast.labels
    assert isinstance(new, ExactStatisticsLabels) and new.pair_flipped is not None
    pair_old, pair_new, flip = old.pair_rows.long(), new.pair_rows.long(), new.pair_flipped
    assert bool(flip.any()) and not bool(flip.all())
    assert bool((fast.first <= fast.second).all())
    first_old, second_old = stats.first[pair_old], stats.second[pair_old]
    torch.testing.assert_close(fast.first[pair_new], torch.where(flip, second_old, first_old))
    torch.testing.assert_close(fast.second[pair_new], torch.where(flip, first_old, second_old))
    assert float(new.counts.sum()) == len(data) and len(fast.first) == len(
        torch.unique(fast.first * 10_000 + fast.second)
    )
    # every row's mean label is the mean of its pairs' labels, a reversed pair's as 1 − y
    pair_label = torch.tensor(np.asarray(data.labels, dtype=np.float64))
    own = torch.where(flip, 1.0 - pair_label, pair_label)
    sums = torch.zeros(len(fast.first), dtype=torch.float64).index_add_(0, pair_new, own)
    torch.testing.assert_close(new.label_means * new.counts, sums, rtol=1e-12, atol=1e-12)
    assert fast_statistics(fast) is fast


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**16), n_segments=st.integers(1, 6), n_pairs=st.integers(1, 60))
def test_merged_reversed_pairs_keep_loss_residual_logits_and_accuracy(seed, n_segments, n_pairs):
    """Merging (u, v) with (v, u): Eq. 1 and its gradient through the rows, every pair's logit and the
    accuracy (ties at z = 0 counted as in the dataset's order) are those of the unmerged rows."""
    rng = np.random.default_rng(seed)
    pairs = rng.integers(0, n_segments, size=(n_pairs, 2))
    keys = pairs[:, 0] * n_segments + pairs[:, 1]
    distinct, rows = np.unique(keys, return_inverse=True)
    labels = rng.choice([0.0, 0.5, 1.0, 0.25], size=n_pairs)
    stats = TablePairs(
        torch.zeros((n_segments, 1), dtype=torch.int64),
        torch.tensor(distinct // n_segments, dtype=torch.int32),
        torch.tensor(distinct % n_segments, dtype=torch.int32),
        GroupedLabels.from_rows(rows.reshape(-1), labels, "cpu"),
        n_table=1,
    )
    merged = merge_reversed(stats)
    scores = torch.tensor(rng.normal(size=n_segments) * rng.choice([0.0, 1.0, 30.0]), dtype=torch.float64)
    if rng.random() < 0.3:
        scores = torch.round(scores)  # ties between segments: z = 0 on rows of distinct segments
    z_old = scores[stats.first.long()] - scores[stats.second.long()]
    z_new = scores[merged.first.long()] - scores[merged.second.long()]
    old, new = stats.labels, merged.labels
    assert float(new.loss(z_new)) == pytest.approx(float(old.loss(z_old)), rel=1e-12, abs=1e-15)
    g_old = torch.zeros(n_segments, dtype=torch.float64)
    g_old.index_add_(0, stats.first.long(), old.residual(z_old)).index_add_(
        0, stats.second.long(), -old.residual(z_old)
    )
    r_new = new.residual(z_new)
    g_new = torch.zeros(n_segments, dtype=torch.float64)
    g_new.index_add_(0, merged.first.long(), r_new).index_add_(0, merged.second.long(), -r_new)
    torch.testing.assert_close(g_new, g_old, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(new.per_pair(z_new), old.per_pair(z_old), rtol=0, atol=1e-12)
    a_old, a_new = old.accuracy(z_old), new.accuracy(z_new)
    assert a_new == pytest.approx(a_old) or (np.isnan(a_old) and np.isnan(a_new))
    kept = fast_statistics(stats)  # fewer rows than INTERLEAVE_MIN_ROWS: the sorted order
    assert len(stats.first) < INTERLEAVE_MIN_ROWS
    assert torch.equal(kept.first, stats.first) and torch.equal(kept.labels.pair_rows, old.pair_rows)


class _GenericStep(ExactRegretLearner):
    """The learner with the base class's step (the generic statistics path) for comparison."""

    def _make_step(self, pairs, params):  # type: ignore[no-untyped-def]
        return PreferenceLearner._make_step(self, pairs, params)


@pytest.mark.parametrize("interleaved", [False, True])
def test_fit_with_the_fast_step_ends_where_the_generic_step_ends(case, interleaved, monkeypatch):
    m, data = case
    if interleaved:  # the rows in the interleaved order, as for ≥ INTERLEAVE_MIN_ROWS distinct pairs
        monkeypatch.setattr(exact_regret_module, "fast_statistics", lambda s: fast_statistics(s, min_rows=0))
    kw = dict(gamma=0.99, seed=0, device="cpu", warm_start="none", n_steps=150)
    fast = ExactRegretLearner(m, **kw).learn(data)
    generic = _GenericStep(m, **kw).learn(data)
    assert fast.final_loss_ == pytest.approx(generic.final_loss_, rel=1e-9)
    np.testing.assert_allclose(fast.weights, generic.weights, rtol=1e-7, atol=1e-9)


def test_linearised_design_is_the_exact_score_difference_at_its_policy(case):
    m, data = case
    learner = _learner(m, warm_start="none")
    stats = _stats(learner, data)
    score = learner.model.score
    rng = np.random.default_rng(1)
    for _ in range(3):
        w = torch.tensor(rng.normal(size=4), dtype=torch.float64)
        with torch.no_grad():
            score.reward.weights.copy_(w)
            exact = stats.differences(score.flat_score_table())  # re-plans at w
        design = linearised_design(stats, score.linearised_advantage(score.optimal_actions))
        torch.testing.assert_close(design @ w, exact, rtol=1e-10, atol=1e-10)


def _objective(design, labels, w, wd):
    z = torch.mv(design, torch.as_tensor(w, dtype=torch.float64))
    return float(labels.loss(z)) + 0.5 * wd * float(np.dot(w, w))


def test_newton_reaches_the_optimum_scipy_finds_on_noisy_labels(case):
    stats, basis = _planned_at_zero(case)
    design = linearised_design(stats, basis)
    w0 = torch.zeros(4, dtype=torch.float64)
    fit = fit_logistic_newton(design, stats.labels, w0, scale=1.0, weight_decay=0.0, max_iter=50)
    assert fit.converged and fit.n_iter < 50

    def fun(w):
        z = design @ torch.as_tensor(w)
        g = design.T @ stats.labels.residual(z) / stats.labels.n_pairs
        return float(stats.labels.loss(z)), g.numpy()

    ref = so.minimize(fun, np.zeros(4), jac=True, method="BFGS", options={"gtol": 1e-10, "maxiter": 1000})
    assert fit.loss == pytest.approx(ref.fun, abs=1e-10)
    np.testing.assert_allclose(fit.weights.numpy(), ref.x, rtol=1e-5, atol=1e-6)


def test_newton_stays_finite_and_bounded_on_separable_labels():
    rng = np.random.default_rng(0)
    design = torch.tensor(rng.normal(size=(200, 3)), dtype=torch.float64)
    w_true = np.array([1.0, -2.0, 0.5])
    labels = (design.numpy() @ w_true > 0).astype(np.float64)  # separable: the optimum is at infinity
    targets = GroupedLabels.from_rows(np.arange(200), labels, "cpu")
    w0 = torch.zeros(3, dtype=torch.float64)
    start = _objective(design, targets, w0.numpy(), 0.0)
    losses = []
    for cap in (1, 5, 20):
        fit = fit_logistic_newton(design, targets, w0, scale=1.0, weight_decay=0.0, max_iter=cap)
        assert torch.isfinite(fit.weights).all() and np.isfinite(fit.loss)
        assert not fit.converged and fit.n_iter <= cap
        assert fit.loss < start
        assert fit.loss == pytest.approx(_objective(design, targets, fit.weights.numpy(), 0.0), rel=1e-12)
        losses.append(fit.loss)
    assert losses[0] > losses[1] > losses[2]  # each accepted step lowers the loss
    direction = fit.weights.numpy() / np.linalg.norm(fit.weights.numpy())
    assert direction @ (w_true / np.linalg.norm(w_true)) > 0.9  # along a separating direction


def test_warm_start_fixed_point_is_a_stationary_point_of_the_exact_loss(case):
    m, data = case
    learner = _learner(m, n_steps=1)
    learner.learn(data)
    assert learner.warm_start_loss_ is not None
    fixed = _learner(m, warm_start="none", init_params=learner.weights)
    # With noisy labels every round converges; where the planned policy repeats, the exact loss is
    # the round's convex loss near w, so its gradient there vanishes.
    loss, (grad,) = fixed.gradients(data, method="analytic")
    assert loss == pytest.approx(learner.warm_start_loss_, rel=1e-9) or loss < learner.warm_start_loss_
    assert np.abs(grad).max() < 1e-6


def test_a_round_solves_the_successor_feature_model_with_the_planned_policy(case):
    """The round's convex problem is the SF regret model with Π = {π_k} and T = 0 (what the rounds fitted
    with 500 Adam steps before): its bounded Newton fit reaches the optimum quasi-Newton finds there."""
    m, data = case
    learner = _learner(m, warm_start="none", init_params=np.array([0.5, -0.3, 0.2, 0.1]))
    stats = _stats(learner, data)
    score = learner.model.score
    with torch.no_grad():
        stats.differences(score.flat_score_table())
    acts = score.optimal_actions
    design = linearised_design(stats, score.linearised_advantage(acts))
    w0 = score.reward.weights.detach().clone()
    fit = fit_logistic_newton(design, stats.labels, w0, scale=1.0, weight_decay=0.0, max_iter=50)
    assert fit.converged
    a = learner.arrays
    pi = np.zeros((1, a.n_states, a.n_actions))
    pi[0, np.arange(a.n_states), acts] = 1.0
    sf = RegretLearner(
        m, policy_set=PolicySet(pi, gamma=0.99), temperature=0.0, gamma=0.99, init_params=w0.numpy(),
        optimizer="quasi_newton", n_steps=500, device="cpu",
    )  # fmt: skip
    sf.learn(data)
    assert fit.loss == pytest.approx(sf.final_loss_, abs=1e-9)
    np.testing.assert_allclose(fit.weights.numpy(), sf.weights, rtol=1e-4, atol=1e-5)


def test_learn_reduces_the_dataset_once(case, monkeypatch):
    import rlhf.learners.base as base

    m, data = case
    calls = []
    real = base.training_data

    def counting(score, *args, **kwargs):
        out = real(score, *args, **kwargs)
        if isinstance(out, TablePairs):  # the partial-return start reduces to ΔΦ rows, apart
            calls.append(type(score).__name__)
        return out

    monkeypatch.setattr(base, "training_data", counting)
    learner = _learner(m, n_steps=5, warm_start_rounds=3)
    learner.learn(data)
    assert learner.warm_start_loss_ is not None
    assert calls == ["ExactRegret"]  # one reduction for the warm start's rounds, exact losses and the fit
