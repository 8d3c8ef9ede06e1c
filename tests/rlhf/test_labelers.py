"""Segment statistics (Eqs. 2–5) and the synthetic labelers, on tiny MDPs built from plain arrays (the
shared ``mdps`` fixture)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray
from scipy.special import expit

from rlhf.labelers import (
    PartialReturnLabeler,
    RegretLabeler,
    SegmentStatistics,
    make_synthetic_dataset,
    noiseless_labels,
    partial_return,
    regret,
    regret_deterministic,
    transition_rewards,
)
from rlhf.planning import argmax_policy, value_iteration
from rlhf.segments import Segments, sample_pairs, sample_segments
from rlhf.types import RewardMDP


def optimal_segments(mdp, gamma: float, n: int, length: int, rng: np.random.Generator) -> Segments:
    reward = (mdp.transition_matrix * transition_rewards(mdp.feature_matrix, mdp.reward_weights)).sum(2)
    vi = value_iteration(mdp.transition_matrix, reward, mdp.terminal_mask, gamma)
    best = argmax_policy(vi.q_values).argmax(axis=1)
    states = np.zeros((n, length + 1), dtype=np.int64)
    states[:, 0] = rng.integers(0, mdp.terminal_mask.size - 1, n)
    actions = np.zeros((n, length), dtype=np.int64)
    for t in range(length):
        actions[:, t] = best[states[:, t]]
        states[:, t + 1] = mdp.transition_matrix[states[:, t], actions[:, t]].argmax(axis=1)
    return Segments(states, actions)


def test_tiny_mdp_satisfies_protocol(mdps) -> None:
    assert isinstance(mdps.chain_mdp(0), RewardMDP)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    length=st.integers(1, 5),
    n_states=st.integers(2, 8),
    n_actions=st.integers(1, 4),
)
def test_regret_forms_agree_at_gamma_one(mdps, seed: int, length: int, n_states: int, n_actions: int) -> None:
    mdp = mdps.chain_mdp(seed, n_states, n_actions)
    stats = SegmentStatistics.from_mdp(mdp, gamma=1.0)
    assert stats.converged
    rng = np.random.default_rng(seed)
    segs = sample_segments(mdp.transition_matrix, 50, rng, length=length, start_dist=mdp.initial_state_dist)
    general = stats.regret(segs)
    np.testing.assert_allclose(general, stats.regret_deterministic(segs), rtol=0, atol=1e-9)
    assert general.min() >= -1e-9  # regret ≥ 0 (Eq. 5, A* ≤ 0)
    # Optimal segments have regret 0.
    np.testing.assert_allclose(stats.regret(optimal_segments(mdp, 1.0, 20, length, rng)), 0.0, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), gamma=st.floats(0.5, 0.999), length=st.integers(1, 4))
def test_regret_forms_differ_by_discounted_values_below_one(
    mdps, seed: int, gamma: float, length: int
) -> None:
    mdp = mdps.chain_mdp(seed, 7, 3)
    stats = SegmentStatistics.from_mdp(mdp, gamma=gamma)
    segs = sample_segments(mdp.transition_matrix, 40, np.random.default_rng(seed), length=length)
    diff = stats.regret(segs) - stats.regret_deterministic(segs)
    expected = (1 - gamma) * stats.values[segs.states[:, 1:]].sum(axis=1)
    np.testing.assert_allclose(diff, expected, atol=1e-8)
    assert stats.regret(segs).min() >= -1e-9
    np.testing.assert_allclose(
        stats.regret(optimal_segments(mdp, gamma, 20, length, np.random.default_rng(seed))), 0.0, atol=1e-8
    )


def test_grid_statistics_known_values(mdps) -> None:
    """On the shared 4 × 5 grid (γ = 1): V* by hand, partial return and both regret forms of known
    segments, and partial return from the (S, A, S) tensor equal to the summed features times w."""
    mdp = mdps.grid_mdp()
    stats = SegmentStatistics.from_mdp(mdp, gamma=1.0)
    # V*(0, 0) = 5: four moves (−1 each, one of them onto a coin, +1) and the goal (+10).
    assert stats.values[0] == 5 and stats.values[14] == 10
    # (2, 4) down -> goal (3, 4): +10, then absorbing (zero reward, zero advantage).
    seg = Segments(np.array([[14, 19, 19, 19]]), np.array([[1, 0, 1]]))
    assert stats.partial_return(seg)[0] == 10
    assert stats.regret(seg)[0] == 0 and stats.regret_deterministic(seg)[0] == 0
    # (0, 0) up bumps (−1) then right twice to (0, 2): −1 −1 −1; V*(0, 2) = 7.
    seg2 = Segments(np.array([[0, 0, 1, 2]]), np.array([[0, 3, 3]]))
    assert stats.partial_return(seg2)[0] == -3
    assert stats.regret(seg2)[0] == 5 - (-3 + 7)
    segs = sample_segments(
        mdp.transition_matrix, 200, np.random.default_rng(1), start_dist=mdp.initial_state_dist
    )
    np.testing.assert_array_equal(
        partial_return(segs, transition_rewards(mdp.feature_matrix, mdp.reward_weights)),
        segs.feature_sums(mdp.feature_matrix) @ mdp.reward_weights,
    )
    np.testing.assert_array_equal(stats.regret(segs), stats.regret_deterministic(segs))
    np.testing.assert_array_equal(partial_return(segs, mdp.reward_matrix), stats.partial_return(segs))


def test_statistics_validate_inputs(mdps) -> None:
    mdp = mdps.chain_mdp(0)
    segs = Segments(np.array([[0, 9]]), np.array([[0]]))
    with pytest.raises(ValueError, match="out of range"):
        partial_return(segs, transition_rewards(mdp.feature_matrix, mdp.reward_weights))
    with pytest.raises(ValueError, match=r"expected shape \(S, A\)"):
        regret(segs, np.zeros(4))
    with pytest.raises(ValueError, match="expected shape"):
        regret_deterministic(Segments(np.array([[0, 1]]), np.array([[0]])), np.zeros((6, 3, 6)), np.zeros(5))
    with pytest.raises(ValueError, match="reward_weights"):
        transition_rewards(mdp.feature_matrix, np.zeros(2))

    @dataclass
    class NoWeights:
        transition_matrix: NDArray
        feature_matrix: NDArray
        terminal_mask: NDArray
        initial_state_dist: NDArray

    bare = NoWeights(mdp.transition_matrix, mdp.feature_matrix, mdp.terminal_mask, mdp.initial_state_dist)
    with pytest.raises(ValueError, match="no reward_weights attribute"):
        RegretLabeler.from_mdp(bare)
    RegretLabeler.from_mdp(bare, mdp.reward_weights)  # explicit weights work
    # A loop that pays forever makes V* infinite at γ = 1: no labels from meaningless advantages.
    loop = mdp.transition_matrix.copy()
    loop[0, 1] = np.eye(6)[0]  # action 1 in state 0 stays there ...
    phi = mdp.feature_matrix * (loop > 0)[..., None]
    phi[0, 1, 0] = [1.0, 0.0, 0.0]  # ... and collects the "gas" feature, here worth +1
    paying = mdps.TinyMDP(loop, phi, mdp.terminal_mask, mdp.initial_state_dist, np.array([1.0, 0.0, 0.0]))
    stats = SegmentStatistics.from_mdp(paying, gamma=1.0)
    assert stats.diverged and not stats.converged
    with pytest.raises(ValueError, match=r"V\* is infinite at gamma = 1\.0 \(a loop pays reward forever\)"):
        RegretLabeler.from_mdp(paying, gamma=1.0)
    RegretLabeler.from_mdp(paying, gamma=0.9)  # finite when discounted


# ----------------------------------------------------------------------------- labelers


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), beta=st.floats(0.01, 5.0))
def test_probabilities_are_complementary(mdps, seed: int, beta: float) -> None:
    mdp = mdps.chain_mdp(seed)
    rng = np.random.default_rng(seed)
    first, second = sample_pairs(mdp.transition_matrix, 30, rng)
    for labeler in (
        RegretLabeler.from_mdp(mdp, gamma=1.0, beta=beta),
        PartialReturnLabeler.from_mdp(mdp, beta=beta),
    ):
        p12, p21 = labeler.probabilities(first, second), labeler.probabilities(second, first)
        np.testing.assert_allclose(p12 + p21, 1.0, atol=1e-12)
        np.testing.assert_array_equal(labeler(first, second) + labeler(second, first), 1.0)
        same = labeler(first, first)
        np.testing.assert_array_equal(same, 0.5)


def test_noiseless_sign_rule_and_tie_tolerance() -> None:
    a = np.array([3.0, 1.0, 2.0, 40.0, 40.0])
    b = np.array([1.0, 3.0, 2.0, 40.0 + 1e-12, 40.0 + 1e-6])
    np.testing.assert_array_equal(noiseless_labels(a, b), [1.0, 0.0, 0.5, 0.5, 0.0])
    np.testing.assert_array_equal(noiseless_labels(a, b, tie_tol=0.0), [1.0, 0.0, 0.5, 0.0, 0.0])


WALK = Segments(np.array([[0, 1, 2, 7]]), np.array([[3, 3, 1]]))  # optimal on the grid: regret 0, return −3
BUMP = Segments(np.array([[0, 0, 0, 0]]), np.array([[0, 0, 0]]))  # three bumps: return −3, regret 3
GOAL = Segments(np.array([[14, 19, 19, 19]]), np.array([[1, 0, 0]]))  # into the goal: +10, regret 0


def test_labels_follow_the_right_statistic(mdps) -> None:
    mdp = mdps.grid_mdp()
    pr = PartialReturnLabeler.from_mdp(mdp)
    rg = RegretLabeler.from_mdp(mdp, gamma=1.0)
    assert pr(BUMP, GOAL)[0] == 0.0 and rg(BUMP, GOAL)[0] == 0.0
    assert pr(WALK, GOAL)[0] == 0.0  # −3 < 10
    assert rg(WALK, GOAL)[0] == 0.5  # both optimal: regret 0 = 0
    assert rg(WALK, BUMP)[0] == 1.0 and pr(WALK, BUMP)[0] == 0.5  # −3 = −3 in partial return


def test_stochastic_label_frequency_matches_logistic(mdps) -> None:
    """Pairs with a few distinct Δ values, 4000 draws each: each group's frequency of label 1 is
    within 4 standard errors of logistic(β Δ)."""
    mdp = mdps.grid_mdp()
    options = [
        WALK,  # regret 0
        Segments(np.array([[0, 0, 1, 2]]), np.array([[0, 3, 3]])),  # regret 1
        BUMP,  # regret 3
    ]
    rng = np.random.default_rng(12345)
    reps = 4000
    beta = 0.7
    labeler = RegretLabeler.from_mdp(mdp, gamma=1.0, noise="stochastic", beta=beta, rng=rng)
    for seg in options:
        first = Segments.concatenate([seg] * reps)
        second = Segments.concatenate([GOAL] * reps)
        p = labeler.probabilities(first, second)
        assert np.all(p == p[0])
        labels = labeler(first, second)
        assert set(np.unique(labels)) <= {0.0, 1.0}
        se = np.sqrt(p[0] * (1 - p[0]) / reps)
        assert abs(labels.mean() - p[0]) < 4 * se + 1e-12, (labels.mean(), p[0])
    # A random sample of many Δ values: calibration of binned frequencies.
    pairs = make_synthetic_dataset(
        mdp, 20_000, np.random.default_rng(7), noise="stochastic", beta=0.3, gamma=1.0
    )
    rg = RegretLabeler.from_mdp(mdp, gamma=1.0)
    delta = rg.delta(pairs.first, pairs.second)
    for d in np.unique(delta):
        sel = delta == d
        if sel.sum() < 400:
            continue
        p = expit(0.3 * d)
        se = np.sqrt(p * (1 - p) / sel.sum())
        assert abs(pairs.labels[sel].mean() - p) < 4.5 * se + 1e-12, (d, pairs.labels[sel].mean(), p)


def test_stochastic_labels_are_seeded(mdps) -> None:
    mdp = mdps.chain_mdp(3)
    first, second = sample_pairs(mdp.transition_matrix, 100, np.random.default_rng(0))
    lab = PartialReturnLabeler.from_mdp(mdp, noise="stochastic", beta=2.0)
    np.testing.assert_array_equal(
        lab(first, second, rng=np.random.default_rng(5)), lab(first, second, rng=np.random.default_rng(5))
    )
    with pytest.raises(ValueError, match="need an rng"):
        lab(first, second)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"beta": 0.0}, "beta must be a finite number > 0"),
        ({"beta": -1.0}, "beta must be a finite number > 0"),
        ({"beta": float("nan")}, "beta must be a finite number > 0"),
        ({"noise": "boltzmann"}, "noise must be one of"),
        ({"tie_tol": -1e-3}, "tie_tol must be"),
        ({"rng": 3}, "rng must be a numpy.random.Generator"),
    ],
)
def test_constructors_validate(mdps, kwargs: dict, message: str) -> None:
    mdp = mdps.chain_mdp(1)
    with pytest.raises(ValueError, match=message):
        RegretLabeler.from_mdp(mdp, **kwargs)
    with pytest.raises(ValueError, match=message):
        PartialReturnLabeler.from_mdp(mdp, **kwargs)


def test_constructors_validate_arrays() -> None:
    with pytest.raises(ValueError, match=r"optimal advantages must be <= 0"):
        RegretLabeler(np.ones((3, 2)))
    with pytest.raises(ValueError, match=r"advantages must be \(S, A\)"):
        RegretLabeler(np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        PartialReturnLabeler(np.full((2, 2, 2), np.nan))
    with pytest.raises(ValueError, match=r"reward must be \(S, A, S\) or \(S, A\)"):
        PartialReturnLabeler(np.zeros((2, 3, 4)))


# ----------------------------------------------------------------------------- synthetic datasets


def test_make_synthetic_dataset(mdps) -> None:
    mdp = mdps.grid_mdp()
    d = make_synthetic_dataset(mdp, 500, np.random.default_rng(0), same_start=True, exclude_absorbing=True)
    assert len(d) == 500 and d.length == 3
    np.testing.assert_array_equal(d.first.start_states, d.second.start_states)
    assert not d.first.has_absorbing(mdp.terminal_mask).any()
    assert not d.second.has_absorbing(mdp.terminal_mask).any()
    assert (mdp.initial_state_dist[d.first.start_states] > 0).all()
    assert set(np.unique(d.labels)) <= {0.0, 0.5, 1.0}
    assert d.metadata["label_model"] == "regret" and d.metadata["source"] == "synthetic"
    rg = RegretLabeler.from_mdp(mdp, gamma=0.999)
    np.testing.assert_array_equal(d.labels, rg(d.first, d.second))
    again = make_synthetic_dataset(
        mdp, 500, np.random.default_rng(0), same_start=True, exclude_absorbing=True
    )
    np.testing.assert_array_equal(again.labels, d.labels)

    pr = make_synthetic_dataset(
        mdp,
        300,
        np.random.default_rng(1),
        label_model="partial_return",
        noise="stochastic",
        beta=0.5,
        length=4,
    )
    assert pr.length == 4 and set(np.unique(pr.labels)) <= {0.0, 1.0}
    with pytest.raises(ValueError, match="label_model must be one of"):
        make_synthetic_dataset(mdp, 10, np.random.default_rng(0), label_model="pr")  # type: ignore[arg-type]


def test_make_synthetic_dataset_stochastic_mdp(mdps) -> None:
    mdp = mdps.grid_mdp(slip=0.2)
    d = make_synthetic_dataset(mdp, 400, np.random.default_rng(2), label_model="partial_return")
    p = mdp.transition_matrix
    for seg in (d.first, d.second):
        assert (p[seg.states[:, :-1], seg.actions, seg.states[:, 1:]] > 0).all()
    # Slips really happen: some recorded next states are not the intended move's target.
    det = mdps.grid_mdp()
    intended = det.transition_matrix[d.first.states[:, :-1], d.first.actions].argmax(axis=-1)
    assert (intended != d.first.states[:, 1:]).any()
    # Partial return counts the realised transitions.
    np.testing.assert_array_equal(
        PartialReturnLabeler.from_mdp(mdp).scores(d.first),
        d.first.feature_sums(mdp.feature_matrix) @ mdp.reward_weights,
    )
    rd = make_synthetic_dataset(mdp, 100, np.random.default_rng(2), label_model="regret", gamma=0.99)
    assert len(rd) == 100 and rd.metadata["gamma"] == 0.99
    rg = RegretLabeler.from_mdp(mdp, gamma=0.99)
    np.testing.assert_array_equal(rd.labels, rg(rd.first, rd.second))
    assert (-rg.scores(rd.first)).min() >= -1e-9  # regret ≥ 0 under slips too (Eq. 5)
