"""``rlhf`` on the thesis' delivery task (SPEC §6): the numbers that only this domain pins down.

``rlhf``'s own tests use hand-made MDPs (``tests/rlhf/conftest.py``); these check the method against
the domain: the known V* table, the terminal-entering features in the successor features, and the
learners' near-optimal behaviour from 3000 noiseless regret preferences.
"""

from __future__ import annotations

import numpy as np
import pytest

from delivery_env import compile_board, delivery_task
from rlhf.evaluation import PolicyEvaluator
from rlhf.labelers import SegmentStatistics, make_synthetic_dataset, partial_return, transition_rewards
from rlhf.learners import AdvantageLearner, ExactRegretLearner, RegretLearner
from rlhf.segments import Segments, sample_segments
from rlhf.successor_features import successor_features
from rlhf.types import SparseTransitions, TransitionFeatures, as_tabular_mdp


@pytest.fixture(scope="module")
def mdp():
    return compile_board(delivery_task())


def test_the_delivery_mdp_declares_every_optional_member(mdp) -> None:
    assert isinstance(mdp, SparseTransitions) and isinstance(mdp, TransitionFeatures)
    arrays = as_tabular_mdp(mdp)
    assert arrays.is_sparse and arrays.n_features == 6
    np.testing.assert_array_equal(arrays.reward_matrix, mdp.reward_matrix)


def test_delivery_statistics_known_values(mdp) -> None:
    stats = SegmentStatistics.from_mdp(mdp, gamma=1.0)
    w = mdp.shape[1]
    # V*(0, 0) = 34 and V*(7, 9) = 50 (REFERENCE A1's table).
    assert stats.values[0] == 34 and stats.values[7 * w + 9] == 50
    # (8, 8) mud, right -> goal (8, 9): +50, then absorbing (zero reward, zero advantage).
    s, g = 8 * w + 8, 8 * w + 9
    seg = Segments(np.array([[s, g, g, g]]), np.array([[3, 0, 1]]))
    assert stats.partial_return(seg)[0] == 50
    assert stats.regret(seg)[0] == 0 and stats.regret_deterministic(seg)[0] == 0
    # (0, 0) up bumps (−1 gas) then right twice onto (0, 2) road block: −1 −1 −2; V*(0,2) = 35.
    seg2 = Segments(np.array([[0, 0, 1, 2]]), np.array([[0, 3, 3]]))
    assert stats.partial_return(seg2)[0] == -4
    assert stats.regret(seg2)[0] == 34 - (-4 + 35)
    segs = sample_segments(
        mdp.transition_sparse, 200, np.random.default_rng(1), start_dist=mdp.initial_state_dist
    )
    np.testing.assert_array_equal(
        partial_return(segs, transition_rewards(mdp.feature_matrix, mdp.reward_weights)),
        segs.feature_sums(mdp.feature_matrix) @ mdp.reward_weights,
    )
    np.testing.assert_array_equal(stats.regret(segs), stats.regret_deterministic(segs))


def test_goal_reward_is_in_the_optimal_successor_features(mdp) -> None:
    ev = PolicyEvaluator.from_mdp(mdp)
    psi_v, _ = successor_features(
        mdp.transition_sparse, mdp.expected_features, ev.optimal_policy, mdp.terminal_mask
    )
    np.testing.assert_allclose(psi_v @ mdp.reward_weights, ev.optimal.values, atol=1e-9)
    s = mdp.board.state(8, 8)  # next to the mud+goal at (8, 9)
    assert psi_v[s] @ mdp.reward_weights == pytest.approx(50.0)  # the reference's SFs give 0 here
    assert psi_v[s][1] == pytest.approx(1.0)  # the goal feature of the terminal-entering transition


def test_learners_are_near_optimal_from_3000_noiseless_regret_preferences(mdp) -> None:
    ev = PolicyEvaluator.from_mdp(mdp)
    ds = make_synthetic_dataset(mdp, 3000, np.random.default_rng(0), label_model="regret", noise="noiseless")
    sf = RegretLearner(mdp, seed=0, device="cpu").learn(ds)
    assert len(sf.policy_set) == 100 and not sf.policy_set.contains(ev.optimal_policy)
    exact = ExactRegretLearner(mdp, seed=0, device="cpu").learn(ds)
    adv = AdvantageLearner(mdp, seed=0, device="cpu").learn(ds)
    for policy in (sf.policy(), exact.policy(), adv.greedy_policy()):
        assert ev.scaled_return(policy) > 0.9
    # Â* planned on as if it were a reward does much worse (thesis §7.3).
    assert ev.scaled_return(adv.policy_from_advantage_as_reward()) < ev.scaled_return(adv.greedy_policy())
