"""The segment sampler (SPEC §1, REFERENCE A6): uniform starts, random actions, absorbing padding,
exclusion of absorbing transitions, same-start pairs, stochastic dynamics, seeding."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from rlhf.segments import Segments, sample_pairs, sample_segments


@pytest.fixture(scope="module")
def MDP(mdps):
    return mdps.grid_mdp()


def _sparse(p: np.ndarray) -> sp.csr_matrix:
    return sp.csr_matrix(p.reshape(-1, p.shape[0]))


def test_uniform_starts_and_actions_follow_the_dynamics(MDP) -> None:
    segs = sample_segments(
        _sparse(MDP.transition_matrix), 20_000, np.random.default_rng(0), start_dist=MDP.initial_state_dist
    )
    assert segs.states.shape == (20_000, 4) and segs.actions.shape == (20_000, 3)
    support = np.flatnonzero(MDP.initial_state_dist > 0)
    counts = np.bincount(segs.start_states, minlength=MDP.n_states)
    assert set(np.flatnonzero(counts)) == set(support)  # never a terminal or wall start
    expected = 20_000 / support.size
    assert np.abs(counts[support] - expected).max() < 5 * np.sqrt(expected)
    action_freq = np.bincount(segs.actions.ravel(), minlength=4) / segs.actions.size
    np.testing.assert_allclose(action_freq, 0.25, atol=0.01)
    p = MDP.transition_matrix
    assert (p[segs.states[:, :-1], segs.actions, segs.states[:, 1:]] == 1).all()
    # After entering a terminal state the segment stays there (absorbing).
    term = MDP.terminal_mask
    absorbing = segs.absorbing_mask(term)
    assert absorbing.any()
    np.testing.assert_array_equal(segs.states[:, 1:][absorbing], segs.states[:, :-1][absorbing])


def test_exclude_absorbing_and_same_start(MDP) -> None:
    first, second = sample_pairs(
        MDP.transition_matrix,
        3000,
        np.random.default_rng(1),
        start_dist=MDP.initial_state_dist,
        terminal_mask=MDP.terminal_mask,
        exclude_absorbing=True,
        same_start=True,
    )
    np.testing.assert_array_equal(first.start_states, second.start_states)
    for segs in (first, second):
        assert not segs.has_absorbing(MDP.terminal_mask).any()
        # Entering a terminal at the last step is allowed (it is not a transition *from* absorbing).
    assert MDP.terminal_mask[first.end_states].any() or MDP.terminal_mask[second.end_states].any()
    with pytest.raises(ValueError, match="exclude_absorbing needs terminal_mask"):
        sample_segments(MDP.transition_matrix, 3, np.random.default_rng(0), exclude_absorbing=True)


def test_stochastic_dynamics_record_sampled_next_states(MDP) -> None:
    det = MDP.transition_matrix
    # Slip: the intended move w.p. 0.7, each of the 3 others w.p. 0.1 (absorbing states stay put).
    p = 0.7 * det + 0.1 * (det.sum(axis=1, keepdims=True) - det)
    p[MDP.terminal_mask] = det[MDP.terminal_mask]
    segs = sample_segments(_sparse(p), 20_000, np.random.default_rng(2), start_dist=MDP.initial_state_dist)
    assert (p[segs.states[:, :-1], segs.actions, segs.states[:, 1:]] > 0).all()
    s0, a0 = segs.states[:, 0], segs.actions[:, 0]
    intended = det[s0, a0].argmax(axis=1)
    slipped = (intended != segs.states[:, 1]).mean()
    expected = (1.0 - p[s0, a0, intended]).mean()  # lands on the intended cell only by bumping into it
    assert abs(slipped - expected) < 5 * np.sqrt(expected * (1 - expected) / s0.size)


def test_seeded_and_validated(MDP) -> None:
    a = sample_segments(MDP.transition_matrix, 50, np.random.default_rng(9), length=5)
    b = sample_segments(MDP.transition_matrix, 50, np.random.default_rng(9), length=5)
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.actions, b.actions)
    assert a.length == 5
    with pytest.raises(ValueError, match="length >= 1"):
        sample_segments(MDP.transition_matrix, 5, np.random.default_rng(0), length=0)
    with pytest.raises(ValueError, match="no state has positive probability"):
        sample_segments(MDP.transition_matrix, 5, np.random.default_rng(0), start_dist=np.zeros(MDP.n_states))
    with pytest.raises(ValueError, match="do not match"):
        Segments(np.zeros((2, 3), dtype=int), np.zeros((2, 3), dtype=int))


def _random_stochastic_mdp(seed: int, n_states: int = 6, n_actions: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    p = rng.dirichlet(np.full(n_states, 0.5), size=(n_states, n_actions))
    p[p < 0.05] = 0.0  # some exact zeros, so zero-probability successors are exercised
    return p / p.sum(axis=2, keepdims=True)


def test_next_state_frequencies_match_the_transition_probabilities() -> None:
    """Each sampled s' follows P(· | s, a): empirical frequencies per (s, a) within 5 σ, never a
    zero-probability successor; the dense and the sparse inputs give the same draws."""
    p = _random_stochastic_mdp(3)
    n_states = p.shape[0]
    segs = sample_segments(p, 60_000, np.random.default_rng(4), length=1)
    s, a, s2 = segs.states[:, 0], segs.actions[:, 0], segs.states[:, 1]
    assert (p[s, a, s2] > 0).all()
    counts = np.zeros_like(p)
    np.add.at(counts, (s, a, s2), 1.0)
    n_sa = counts.sum(axis=2, keepdims=True)
    sigma = np.sqrt(n_sa * p * (1 - p)) + 1e-9
    assert np.all(np.abs(counts - n_sa * p) <= 5 * sigma + 1)
    sparse = sample_segments(
        sp.csr_matrix(p.reshape(-1, n_states)), 60_000, np.random.default_rng(4), length=1
    )
    np.testing.assert_array_equal(sparse.states, segs.states)
    np.testing.assert_array_equal(sparse.actions, segs.actions)


def test_bad_starts_masks_and_retry_caps(MDP) -> None:
    p = MDP.transition_matrix
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match=r"start_states: state -1 is outside 0\.\.19"):
        sample_segments(p, 2, rng, start_states=np.array([0, -1]))
    with pytest.raises(ValueError, match=r"start_states: state 20 is outside 0\.\.19"):
        sample_segments(p, 2, rng, start_states=np.array([20, 0]))
    with pytest.raises(ValueError, match="start_states: expected integer state indices"):
        sample_segments(p, 2, rng, start_states=np.array([0.5, 1.0]))
    with pytest.raises(ValueError, match=r"start_dist: expected shape \(20,\), got \(19,\)"):
        sample_segments(p, 2, rng, start_dist=np.ones(19) / 19)
    with pytest.raises(ValueError, match=r"terminal_mask: expected shape \(20,\), got \(3,\)"):
        sample_segments(p, 2, rng, terminal_mask=np.zeros(3, dtype=bool))
    with pytest.raises(ValueError, match="max_tries must be at least 1"):
        sample_segments(p, 2, rng, max_tries=0)
    # One try is enough when no segment needs resampling (a start far from every terminal, L = 1).
    segs = sample_segments(
        p,
        4,
        rng,
        length=1,
        start_states=np.zeros(4, dtype=np.int64),
        terminal_mask=MDP.terminal_mask,
        exclude_absorbing=True,
        max_tries=1,
    )
    assert len(segs) == 4 and not segs.has_absorbing(MDP.terminal_mask).any()
    # A start next to the goal (row 2, col 4; the goal is below it) cannot always avoid it in one try.
    with pytest.raises(ValueError, match="could not avoid absorbing transitions in 1 tries"):
        sample_segments(
            p,
            200,
            rng,
            length=3,
            start_states=np.full(200, 14),
            terminal_mask=MDP.terminal_mask,
            exclude_absorbing=True,
            max_tries=1,
        )
