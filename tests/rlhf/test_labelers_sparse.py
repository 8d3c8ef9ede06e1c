"""The sparse segment statistics (``TransitionReward``): the same numbers as the dense ``(S, A, S)`` path on
hand-made MDPs, and memory that grows with the transitions, not with ``S²``, on a large sparse-only MDP."""

from __future__ import annotations

import tracemalloc
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from rlhf.labelers import (
    PartialReturnLabeler,
    RegretLabeler,
    SegmentStatistics,
    TransitionReward,
    make_synthetic_dataset,
    partial_return,
    regret_deterministic,
    transition_rewards,
)
from rlhf.planning import value_iteration
from rlhf.segments import Segments, sample_segments
from rlhf.types import as_tabular_mdp


def dense_statistics(mdp, gamma: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The dense path this module replaced: ``(S, A, S)`` reward and A* from ``Σ_s' P r``."""
    reward = transition_rewards(mdp.feature_matrix, mdp.reward_weights)
    vi = value_iteration(
        mdp.transition_matrix, (mdp.transition_matrix * reward).sum(2), mdp.terminal_mask, gamma
    )
    return reward, np.asarray(vi.advantages)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), gamma=st.sampled_from([0.9, 0.999]), length=st.integers(1, 4))
def test_matches_the_dense_path_on_random_stochastic_mdps(mdps, seed: int, gamma: float, length: int) -> None:
    mdp = mdps.random_mdp(seed)
    reward, adv = dense_statistics(mdp, gamma)
    tr = TransitionReward(as_tabular_mdp(mdp), mdp.reward_weights)
    s, a, s2 = np.meshgrid(*(np.arange(n) for n in reward.shape), indexing="ij")
    np.testing.assert_array_equal(tr(s, a, s2), reward)  # every (s, a, s'), off the support too
    np.testing.assert_allclose(tr.expected(), (mdp.transition_matrix * reward).sum(2), rtol=1e-13, atol=1e-13)
    stats = SegmentStatistics.from_mdp(mdp, gamma=gamma)
    np.testing.assert_allclose(stats.advantages, adv, rtol=1e-10, atol=1e-10)
    segs = sample_segments(mdp.transition_matrix, 60, np.random.default_rng(seed), length=length)
    # φ·w of the gathered transitions: the same dot products as the dense tensor's, to the last bit or two
    # (the BLAS kernel's order depends on the array's shape)
    np.testing.assert_allclose(
        stats.partial_return(segs), partial_return(segs, reward), rtol=1e-14, atol=1e-14
    )
    np.testing.assert_allclose(
        stats.regret_deterministic(segs),
        regret_deterministic(segs, reward, stats.values),
        rtol=1e-12,
        atol=1e-12,
    )


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), n_states=st.integers(3, 9), n_actions=st.integers(1, 4))
def test_deterministic_mdps_give_the_dense_path_bit_for_bit(
    mdps, seed: int, n_states: int, n_actions: int
) -> None:
    mdp = mdps.chain_mdp(seed, n_states, n_actions)
    reward, adv = dense_statistics(mdp, 0.999)
    stats = SegmentStatistics.from_mdp(mdp)
    np.testing.assert_array_equal(stats.advantages, adv)
    np.testing.assert_array_equal(stats.reward.expected(), (mdp.transition_matrix * reward).sum(2))
    for label_model in ("regret", "partial_return"):
        ds = make_synthetic_dataset(mdp, 200, np.random.default_rng(seed), label_model=label_model)
        ref = RegretLabeler(adv) if label_model == "regret" else PartialReturnLabeler(reward)
        np.testing.assert_array_equal(ds.labels, ref(ds.first, ds.second))


def test_partial_return_labeler_accepts_either_form(mdps) -> None:
    mdp = mdps.random_mdp(3)
    segs = sample_segments(mdp.transition_matrix, 100, np.random.default_rng(0), length=3)
    other = sample_segments(mdp.transition_matrix, 100, np.random.default_rng(1), length=3)
    sparse = PartialReturnLabeler.from_mdp(mdp, noise="stochastic", beta=0.3)
    dense = PartialReturnLabeler(
        transition_rewards(mdp.feature_matrix, mdp.reward_weights), noise="stochastic", beta=0.3
    )
    assert isinstance(sparse.reward, TransitionReward)
    np.testing.assert_array_equal(sparse.probabilities(segs, other), dense.probabilities(segs, other))
    np.testing.assert_array_equal(
        sparse(segs, other, rng=np.random.default_rng(5)), dense(segs, other, rng=np.random.default_rng(5))
    )


def test_bad_weights_and_segments_are_one_line_errors(mdps) -> None:
    arrays = as_tabular_mdp(mdps.random_mdp(0))
    with pytest.raises(ValueError, match=r"reward_weights: expected 4 finite numbers, got shape \(3,\)"):
        TransitionReward(arrays, np.zeros(3))
    with pytest.raises(ValueError, match="reward_weights: expected 4 finite numbers"):
        TransitionReward(arrays, np.array([0.0, np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="mdp must be MDPArrays"):
        TransitionReward(mdps.random_mdp(0), np.zeros(4))  # type: ignore[arg-type]
    stats = SegmentStatistics.from_mdp(arrays)
    with pytest.raises(ValueError, match="state index 9 out of range for 7 states"):
        stats.partial_return(Segments(np.array([[0, 9]]), np.array([[0]])))
    with pytest.raises(ValueError, match=r"values: expected shape \(7,\)"):
        regret_deterministic(Segments(np.array([[0, 1]]), np.array([[0]])), stats.reward, np.zeros(5))


@dataclass(frozen=True, eq=False)
class SparseChain:
    """A long corridor given only sparsely: ``transition_sparse``, ``expected_features`` and ``features``.
    Action 0 steps right, action 1 stays; the last state is terminal and entering it pays. Its dense
    ``(S, A, S, K)`` tensor would be ``S² · A · K · 8`` bytes (3.2 GB at S = 10,000): reading it fails."""

    n: int

    @cached_property
    def transition_sparse(self) -> sp.csr_matrix:
        s = np.arange(self.n)
        nxt = np.stack([np.minimum(s + 1, self.n - 1), s], axis=1)
        nxt[-1] = self.n - 1
        rows = np.arange(2 * self.n)
        return sp.csr_matrix((np.ones(2 * self.n), (rows, nxt.ravel())), shape=(2 * self.n, self.n))

    @property
    def transition_matrix(self) -> NDArray[np.float64]:
        raise AssertionError("the dense transition matrix was read")

    @property
    def feature_matrix(self) -> NDArray[np.float64]:
        raise AssertionError("the dense feature matrix was read")

    @cached_property
    def terminal_mask(self) -> NDArray[np.bool_]:
        term = np.zeros(self.n, dtype=bool)
        term[-1] = True
        return term

    @cached_property
    def initial_state_dist(self) -> NDArray[np.float64]:
        return np.full(self.n, 1.0 / self.n)

    @property
    def reward_weights(self) -> NDArray[np.float64]:
        return np.array([-1.0, 10.0])

    def features(
        self, state: NDArray[np.int64], action: NDArray[np.int64], next_state: NDArray[np.int64]
    ) -> NDArray[np.float64]:
        del action
        s, s2 = np.broadcast_arrays(np.asarray(state), np.asarray(next_state))
        live = s != self.n - 1
        return np.stack([live * 1.0, (live & (s2 == self.n - 1)) * 1.0], axis=-1)

    @cached_property
    def expected_features(self) -> NDArray[np.float64]:
        s = np.arange(self.n)
        nxt = self.transition_sparse.indices.reshape(self.n, 2)
        return self.features(s[:, None], np.zeros((self.n, 2), dtype=np.int64), nxt)


def test_a_sparse_only_mdp_is_labelled_without_dense_arrays() -> None:
    n = 10_000
    mdp = SparseChain(n)
    assert mdp.transition_sparse.nnz == 2 * n and mdp.expected_features.shape == (n, 2, 2)  # built first
    tracemalloc.start()
    stats = SegmentStatistics.from_mdp(mdp)
    ds = make_synthetic_dataset(mdp, 2000, np.random.default_rng(0), label_model="regret")
    pr = PartialReturnLabeler.from_mdp(mdp)(ds.first, ds.second)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 50 * 2**20, f"peak {peak / 2**20:.0f} MiB: more than the transitions' O(S·A) arrays"
    # Known answers: V*(s) = 10 − (n − 1 − s) (walk right; γ = 1 would telescope), staying costs 1 − γ·…
    walk = stats.regret(Segments(np.array([[0, 1, 2, 3]]), np.zeros((1, 3), dtype=np.int64)))
    np.testing.assert_allclose(walk, [0.0], atol=1e-9)
    assert stats.regret(Segments(np.array([[0, 0]]), np.array([[1]])))[0] > 0  # staying loses time
    np.testing.assert_array_equal(
        stats.partial_return(
            Segments(np.array([[n - 3, n - 2, n - 1, n - 1]]), np.zeros((1, 3), dtype=np.int64))
        ),
        [-1.0 - 1.0 + 10.0],
    )
    assert set(np.unique(ds.labels)) <= {0.0, 0.5, 1.0} and set(np.unique(pr)) <= {0.0, 0.5, 1.0}
