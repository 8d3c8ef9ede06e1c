"""The host (NumPy) full-batch steps (``rlhf.learners._host_steps``) against the torch path they replace:
Adam against ``torch.optim.adam.adam``, Eq. 1 against ``GroupedLabels``, every kernel's forward and
vector–Jacobian product against the torch hand-derived one (itself tested against autograd), and whole
fits — warm-up, best-loss selection, fitted β, weight decay — against ``gradient="analytic"``."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.optim.adam import adam as torch_adam

from rlhf.labelers import make_synthetic_dataset
from rlhf.learners import (
    ExactRegretLearner,
    RegretLearner,
    _host_steps,
)
from rlhf.learners._gradients import analytic_gradient
from rlhf.learners._host_steps import HostAdam, HostLabels, host_kernel
from rlhf.learners._pair_statistics import GroupedLabels
from rlhf.learners._training import HostStep
from rlhf.successor_features import PolicySet, generate_policy_set
from rlhf.types import as_tabular_mdp


@pytest.fixture(scope="module")
def mdp(mdps):
    return mdps.random_mdp(3, n_states=12, n_actions=3, n_features=4)


@pytest.fixture(scope="module")
def policy_set(mdp):
    a = as_tabular_mdp(mdp)
    return generate_policy_set(
        a.transition, a.expected_features, a.terminal_mask, a.reward_weights, np.random.default_rng(0),
        n_policies=15, gamma=0.95,
    )  # fmt: skip


@pytest.fixture(scope="module")
def dataset(mdp):
    return make_synthetic_dataset(mdp, 400, np.random.default_rng(2), noise="stochastic", gamma=0.95)


def make(mdps, kind: str, mdp, policy_set, **kw):
    """``mdps.learner`` with the dataset's γ = 0.95 for the regret kinds."""
    if kind.startswith("regret"):
        kw.setdefault("gamma", 0.95)
    return mdps.learner(kind, mdp, policy_set, **kw)


KINDS = ["pr_reward", "pr_tabular", "advantage", "regret_sf_reward", "regret_sf_tabular"]


# ------------------------------------------------------------------------------------------------ Adam
@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**16), st.sampled_from([(), (6,), (5, 4)]), st.integers(1, 60))
def test_host_adam_steps_as_torch_fused_adam(seed, shape, steps) -> None:
    rng = np.random.default_rng(seed)
    start = rng.normal(size=shape)
    mine = start.copy()
    host = HostAdam([mine])
    theirs = torch.tensor(start.copy())
    m, v = torch.zeros_like(theirs), torch.zeros_like(theirs)
    count = torch.zeros((), dtype=torch.float32)
    for _k in range(steps):
        g = rng.normal(size=shape) * 10.0 ** rng.integers(-6, 3)
        lr = float(rng.uniform(0.01, 2.0))
        host.step([np.asarray(g)], lr)
        torch_adam([theirs], [torch.tensor(g)], [m], [v], [], [count], foreach=None, fused=True,
                   amsgrad=False, beta1=0.9, beta2=0.999, lr=lr, weight_decay=0.0, eps=1e-8, maximize=False)  # fmt: skip
        np.testing.assert_allclose(mine, theirs.numpy(), rtol=1e-12, atol=1e-12)
    assert host.step_count == steps


# ------------------------------------------------------------------------------------------------ Eq. 1
@settings(max_examples=40, deadline=None)
@given(
    st.integers(0, 2**16),
    st.integers(1, 300),
    st.booleans(),
    st.booleans(),
    st.sampled_from([1.0, 30.0, 900.0]),
)
def test_host_loss_and_residual_equal_the_grouped_labels(seed, rows, counted, on_torch, scale) -> None:
    """Both branches (NumPy, torch ops) and the overflow-safe form (|z| up to 900) give GroupedLabels'
    loss (``binary_cross_entropy_with_logits``) and residual ``c (σ(z) − ȳ)``."""
    rng = np.random.default_rng(seed)
    means = rng.choice([0.0, 1.0, 0.5, 0.3], size=rows)
    counts = rng.integers(1, 5, size=rows).astype(np.float64) if counted else None
    n = int(counts.sum()) if counted else rows
    labels = GroupedLabels(
        torch.tensor(means), None if counts is None else torch.tensor(counts),
        torch.zeros(rows, dtype=torch.float64), torch.zeros(rows, dtype=torch.float64),
        torch.zeros(n, dtype=torch.int64), n,
    )  # fmt: skip
    host = HostLabels(labels)
    host.use_torch = on_torch
    z = rng.normal(size=rows) * scale
    loss, residual = host.evaluate(z.copy())
    zt = torch.tensor(z)
    assert loss == pytest.approx(float(labels.loss(zt)), rel=1e-12, abs=1e-15)
    np.testing.assert_allclose(residual, labels.residual(zt).numpy(), rtol=1e-12, atol=1e-15)


def test_the_torch_branch_is_chosen_by_the_number_of_rows(monkeypatch) -> None:
    def labels(rows: int) -> GroupedLabels:
        zeros = torch.zeros(rows, dtype=torch.float64)
        return GroupedLabels(zeros, None, zeros, zeros, torch.zeros(rows, dtype=torch.int64), rows)

    monkeypatch.setattr(_host_steps, "TORCH_ROWS", 10)
    assert not HostLabels(labels(9)).use_torch and HostLabels(labels(10)).use_torch


# ------------------------------------------------------------------------------------------------ kernels
@pytest.mark.parametrize(
    "kind", [*KINDS, "regret_sf_reward_hard", "regret_sf_tabular_hard", "regret_sf_reward_sparse"]
)
@pytest.mark.parametrize("matrix", [False, True])
def test_kernels_give_the_torch_forward_and_vjp(
    kind, matrix, mdps, mdp, policy_set, dataset, monkeypatch
) -> None:
    """The host kernel's score differences and ``g ↦ ∂(g·d)/∂θ`` equal the torch hand-derived ones, on
    the sparse-count (``matrix``) and the gather statistics, for T > 0 and the hard max (T = 0), dense
    and sparse transitions, and pairs sorted or not by their first segment."""
    monkeypatch.setattr("rlhf.learners._pair_statistics.GATHER_REPEATS", 0 if not matrix else 10**9)
    kw: dict = {"init_std": 0.8, "seed": 4}
    if kind.endswith("_hard"):
        kw["temperature"] = 0.0
    if kind.endswith("_sparse"):
        kw["transition_format"] = "sparse"
    learner = make(mdps, kind.removesuffix("_hard").removesuffix("_sparse"), mdp, policy_set, **kw)
    data = learner._data(dataset, fit=True)
    score = learner.model.score
    kernel = host_kernel(score, data)
    assert kernel is not None
    d, vjp = kernel()
    with torch.no_grad():
        d_t, vjp_t = analytic_gradient(score, data)(None)
        scale = float(d_t.abs().max())
        np.testing.assert_allclose(d, d_t.numpy(), rtol=1e-11, atol=1e-12 * scale)
        g = np.random.default_rng(0).normal(size=d.shape)
        expected = vjp_t(torch.tensor(g)).numpy()
    np.testing.assert_allclose(vjp(g), expected, rtol=1e-9, atol=1e-9 * float(np.abs(expected).max()))
    if hasattr(kernel, "segments") and kernel.segments.x is None:  # the fallback for unsorted pairs
        pairs = kernel.segments.pairs
        pairs.sorted = False
        np.testing.assert_allclose(kernel()[0], d, rtol=1e-13, atol=1e-13 * scale)
        np.testing.assert_allclose(kernel()[1](g), vjp(g), rtol=1e-12, atol=1e-12)


def test_only_the_supported_models_get_a_host_kernel(mdps, mdp, policy_set, dataset) -> None:
    exact = ExactRegretLearner(mdp, features="reward", warm_start="none", device="cpu")
    assert host_kernel(exact.model.score, exact._data(dataset, fit=True)) is None
    pr = make(mdps, "pr_reward", mdp, policy_set)
    table = make(mdps, "pr_tabular", mdp, policy_set)
    assert host_kernel(pr.model.score, table._data(dataset, fit=True)) is None  # wrong statistics
    assert host_kernel(pr.model.score, pr._data(dataset, fit=True)) is not None
    assert isinstance(pr._make_step(pr._data(dataset, fit=True), pr._trainable())[0], HostStep)
    torch_path = make(mdps, "pr_reward", mdp, policy_set, gradient="analytic")
    assert not isinstance(
        torch_path._make_step(torch_path._data(dataset, fit=True), torch_path._trainable())[0], HostStep
    )


def test_a_host_kernel_handles_empty_policy_values(mdp, dataset) -> None:
    """A one-policy Π (softmax over one value) still gives the torch forward."""
    a = as_tabular_mdp(mdp)
    one = PolicySet(np.full((1, a.n_states, a.n_actions), 1.0 / a.n_actions), np.zeros((1, 0)), 0.95)
    learner = RegretLearner(mdp, features="reward", policy_set=one, gamma=0.95, init_std=0.5, device="cpu")
    data = learner._data(dataset, fit=True)
    d = host_kernel(learner.model.score, data)()[0]
    with torch.no_grad():
        np.testing.assert_allclose(
            d, analytic_gradient(learner.model.score, data)(None)[0].numpy(), atol=1e-10
        )


# ------------------------------------------------------------------------------------------------ fits
OPTIONS = [
    {},
    {"beta": "fit", "beta_init": 0.7, "weight_decay": 0.05},
    {"beta": 2.0, "warmup_steps": 0},
    {"fit_reward": False, "beta": "fit"},
    {"select_best": False},
]


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("options", OPTIONS)
def test_host_fits_equal_the_torch_fits(kind, options, mdps, mdp, policy_set, dataset) -> None:
    """Same loss curve (every step's loss, seen by a callback), best and final loss, parameters, β,
    step and pair counts as ``gradient="analytic"`` (torch ops, fused Adam), to round-off."""
    runs = []
    for gradient in ("analytic", "auto"):
        kw = {"init_std": 0.3, "seed": 1, "n_steps": 30, "learning_rate": 0.3, "warmup_steps": 8, **options}
        learner = make(mdps, kind, mdp, policy_set, gradient=gradient, **kw)
        losses: list[float] = []
        learner.learn(
            dataset, callback=lambda loc, _g, losses=losses: bool(losses.append(loc["loss_value"])) or True
        )
        params = [p.detach().numpy().copy() for p in learner.model.parameters()]
        runs.append((learner, np.array(losses), params))
    (a, la, pa), (b, lb, pb) = runs
    assert a.n_steps_done_ == b.n_steps_done_ == 30 and a.num_timesteps == b.num_timesteps
    np.testing.assert_allclose(lb, la, rtol=1e-10)
    if a.select_best:
        assert b.best_loss_ == pytest.approx(a.best_loss_, rel=1e-11)
        assert b.final_loss_ == pytest.approx(a.final_loss_, rel=1e-11)
    else:
        assert a.final_loss_ is None and b.final_loss_ is None
    for x, y in zip(pb, pa):
        np.testing.assert_allclose(x, y, rtol=1e-8, atol=1e-10)
    assert b.loss(dataset) == pytest.approx(a.loss(dataset), rel=1e-11)
    # pairs the model ties (equal scores) are decided by round-off: only they may count differently
    tied = np.abs(a.predict_proba(dataset.first, dataset.second) - 0.5) < 1e-9
    assert abs(b.accuracy(dataset) - a.accuracy(dataset)) <= tied.mean() + 1e-12


def test_best_loss_selection_keeps_the_best_parameters_seen(mdps, mdp, policy_set, dataset) -> None:
    """With a step too large the loss goes up: the host path restores the parameters of the lowest loss
    seen, as the torch path does, and reports that loss."""
    runs = []
    for gradient in ("analytic", "auto"):
        learner = make(mdps, "pr_tabular", mdp, policy_set, gradient=gradient, learning_rate=5.0, n_steps=4, seed=0,
                       init_std=0.1)  # fmt: skip
        losses: list[float] = []
        learner.learn(
            dataset, callback=lambda loc, _g, losses=losses: bool(losses.append(loc["loss_value"])) or True
        )
        runs.append((learner, losses))
    for learner, losses in runs:
        assert min(losses) < losses[-1]
        assert learner.final_loss_ == pytest.approx(min(losses), rel=1e-12)
        assert learner.loss(dataset) == pytest.approx(min(losses), rel=1e-12)
    np.testing.assert_allclose(runs[1][0].reward_matrix, runs[0][0].reward_matrix, rtol=1e-9, atol=1e-12)


def test_the_host_step_refuses_minibatch_rows(mdps, mdp, policy_set, dataset) -> None:
    learner = make(mdps, "pr_reward", mdp, policy_set)
    step = learner._make_step(learner._data(dataset, fit=True), learner._trainable())[0]
    with pytest.raises(ValueError, match="full batch only"):
        step(torch.arange(3), None)  # type: ignore[arg-type]
