"""Tabular policies: SB3's predict contract, greedy-Â*, and the policy of a learned reward."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from rlhf.evaluation import PolicyEvaluator
from rlhf.planning import value_iteration
from rlhf.policies import GreedyAdvantagePolicy, TabularPolicy, observation_to_states, policy_from_reward


@pytest.fixture(scope="module")
def mdp(mdps):
    return mdps.grid_mdp()


@pytest.fixture(scope="module")
def evaluator(mdp):
    return PolicyEvaluator.from_mdp(mdp)


def _advantage_with_ties() -> np.ndarray:
    # state 0: actions 1 and 3 tie; state 1: action 0 best; state 2: all tie.
    return np.array([[-1.0, 0.0, -2.0, 0.0], [0.0, -1.0, -1.0, -3.0], [0.0, 0.0, 0.0, 0.0]])


class TestPredictShapes:
    def setup_method(self) -> None:
        self.policy = GreedyAdvantagePolicy(_advantage_with_ties(), seed=0)

    @pytest.mark.parametrize("obs", [1, np.int64(1), np.array(1), np.array(1.0)])
    def test_single_index(self, obs) -> None:
        actions, state = self.policy.predict(obs, deterministic=True)
        assert isinstance(actions, np.ndarray) and actions.shape == () and actions.dtype == np.int64
        assert int(actions) == 0 and state is None

    def test_batch_of_indices(self) -> None:
        actions, _ = self.policy.predict(np.array([0, 1, 2, 1]), deterministic=True)
        assert actions.shape == (4,)
        np.testing.assert_array_equal(actions, [1, 0, 0, 0])

    def test_column_batch(self) -> None:
        actions, _ = self.policy.predict(np.array([[1], [1], [0]]), deterministic=True)
        np.testing.assert_array_equal(actions, [0, 0, 1])

    def test_one_hot(self) -> None:
        actions, _ = self.policy.predict(np.array([0.0, 1.0, 0.0]), deterministic=True)
        assert actions.shape == () and int(actions) == 0
        batch = np.eye(3, dtype=np.float32)[[1, 0]]
        actions, _ = self.policy.predict(batch, deterministic=True)
        np.testing.assert_array_equal(actions, [0, 1])

    def test_integer_vector_of_length_s_is_a_batch(self) -> None:
        # A length-S integer vector is indices, never one-hot (SB3 vec envs give integer indices).
        actions, _ = self.policy.predict(np.array([0, 1, 0]), deterministic=True)
        np.testing.assert_array_equal(actions, [1, 0, 1])

    def test_state_passes_through(self) -> None:
        marker = (np.zeros(2),)
        _, state = self.policy.predict(0, state=marker, episode_start=np.array([True]))
        assert state is marker

    @pytest.mark.parametrize(
        "obs", [3, -1, np.array([0, 5]), np.array([0.5]), np.zeros((2, 3)), np.zeros((2, 2, 2))]
    )
    def test_bad_observations(self, obs) -> None:
        with pytest.raises(ValueError, match="observation"):
            self.policy.predict(obs)


def test_stochastic_predict_is_uniform_over_ties() -> None:
    policy = GreedyAdvantagePolicy(_advantage_with_ties(), seed=1)
    actions, _ = policy.predict(np.zeros(4000, dtype=np.int64))
    counts = np.bincount(actions, minlength=4)
    assert counts[0] == counts[2] == 0
    assert abs(counts[1] - 2000) < 200 and abs(counts[3] - 2000) < 200
    all_tie, _ = policy.predict(np.full(4000, 2))
    assert set(np.unique(all_tie)) == {0, 1, 2, 3}
    np.testing.assert_allclose(policy.probabilities[0], [0, 0.5, 0, 0.5])


def test_near_ties_within_tolerance() -> None:
    adv = np.array([[0.0, -1e-9, -1.0, -1e-3]])
    np.testing.assert_allclose(GreedyAdvantagePolicy(adv, tol=1e-6).probabilities, [[0.5, 0.5, 0, 0]])
    np.testing.assert_allclose(GreedyAdvantagePolicy(adv, tol=0.0).probabilities, [[1, 0, 0, 0]])


def test_seeded_sampling_is_reproducible() -> None:
    obs = np.arange(3).repeat(50)
    a1, _ = GreedyAdvantagePolicy(_advantage_with_ties(), seed=7).predict(obs)
    a2, _ = GreedyAdvantagePolicy(_advantage_with_ties(), seed=7).predict(obs)
    np.testing.assert_array_equal(a1, a2)


def test_tabular_policy_samples_its_probabilities() -> None:
    pi = np.array([[0.1, 0.2, 0.3, 0.4]])
    actions, _ = TabularPolicy(pi, seed=0).predict(np.zeros(20000, dtype=np.int64))
    np.testing.assert_allclose(np.bincount(actions, minlength=4) / 20000, pi[0], atol=0.015)


def test_sampling_never_picks_a_zero_probability_action() -> None:
    """Edge draws u = 0 and u → 1 land on actions with positive probability."""

    class FixedDraws:
        def __init__(self, u: float) -> None:
            self.u = u

        def random(self, n: int) -> np.ndarray:
            return np.full(n, self.u)

    policy = TabularPolicy(np.array([[0.0, 0.5, 0.0, 0.5], [0.0, 0.0, 1.0, 0.0]]))
    for u, expected in ((0.0, [1, 2]), (0.5, [3, 2]), (np.nextafter(1.0, 0.0), [3, 2])):
        policy.rng = FixedDraws(u)  # type: ignore[assignment]
        np.testing.assert_array_equal(policy.predict(np.array([0, 1]))[0], expected)


@pytest.mark.parametrize(
    "table", [np.zeros((0, 4)), np.array([[0.5, 0.6]]), np.array([[1.5, -0.5]]), np.ones(4) / 4]
)
def test_tabular_policy_rejects_bad_tables(table) -> None:
    with pytest.raises(ValueError, match="probabilities"):
        TabularPolicy(table)


def test_greedy_advantage_rejects_nan() -> None:
    with pytest.raises(ValueError, match="advantage"):
        GreedyAdvantagePolicy(np.array([[0.0, np.nan]]))


@settings(max_examples=50, deadline=None)
@given(
    arrays(
        np.float64, st.tuples(st.integers(1, 6), st.integers(1, 5)), elements=st.integers(-3, 3).map(float)
    )
)
def test_greedy_support_is_the_argmax_set(adv: np.ndarray) -> None:
    policy = GreedyAdvantagePolicy(adv, seed=0)
    best = adv == adv.max(axis=1, keepdims=True)
    np.testing.assert_array_equal(policy.probabilities > 0, best)
    det, _ = policy.predict(np.arange(adv.shape[0]), deterministic=True)
    np.testing.assert_array_equal(det, np.argmax(adv, axis=1))
    sampled, _ = policy.predict(np.arange(adv.shape[0]))
    assert best[np.arange(adv.shape[0]), sampled].all()


def test_observation_to_states_reports_vectorization() -> None:
    assert observation_to_states(2, 5)[1] is False
    states, vec = observation_to_states(np.array([[0], [4]]), 5)
    assert vec and states.tolist() == [0, 4]


def test_policy_from_true_reward_is_optimal(mdp, evaluator) -> None:
    policy = policy_from_reward(mdp, mdp.reward_matrix)
    np.testing.assert_allclose(policy.probabilities, evaluator.optimal_policy)
    assert evaluator.scaled_return(policy.probabilities) == pytest.approx(1.0)
    dense = TabularPolicy.from_reward(mdp.transition_matrix, mdp.reward_matrix, mdp.terminal_mask)
    np.testing.assert_allclose(dense.probabilities, policy.probabilities)


def test_greedy_true_advantage_is_optimal(mdp, evaluator) -> None:
    res = value_iteration(mdp.transition_matrix, mdp.reward_matrix, mdp.terminal_mask, 0.999)
    policy = GreedyAdvantagePolicy(res.advantages)
    assert evaluator.scaled_return(policy.probabilities) == pytest.approx(1.0)
    # From Q-values directly: the same policy.
    np.testing.assert_allclose(TabularPolicy.from_q_values(res.q_values).probabilities, policy.probabilities)


def test_evaluate_policy_runs_on_greedy_advantage(mdps, mdp) -> None:
    v1 = value_iteration(mdp.transition_matrix, mdp.reward_matrix, mdp.terminal_mask, 1.0)
    res = value_iteration(mdp.transition_matrix, mdp.reward_matrix, mdp.terminal_mask, 0.999)
    policy = GreedyAdvantagePolicy(res.advantages, seed=0)
    env = Monitor(mdps.TabularEnv(mdp, max_episode_steps=100))
    env.reset(seed=0)
    for deterministic in (True, False):
        rewards, lengths = evaluate_policy(
            policy, env, n_eval_episodes=25, deterministic=deterministic, return_episode_rewards=True
        )
        # Optimal episodes: undiscounted return is V*_{γ=1}(s0) ∈ [5, 10], short and integral.
        assert min(rewards) >= v1.values[mdp.initial_state_dist > 0].min() - 1e-9
        assert max(rewards) <= 10 and max(lengths) <= 10
        np.testing.assert_allclose(rewards, np.round(rewards))
    random_policy = TabularPolicy(np.full((mdp.n_states, 4), 0.25), seed=0)
    mean_random, _ = evaluate_policy(random_policy, env, n_eval_episodes=25)
    mean_greedy, _ = evaluate_policy(policy, env, n_eval_episodes=25)
    assert mean_greedy > mean_random + 5


def test_policies_save_and_load_in_the_folder_format(tmp_path) -> None:
    greedy = GreedyAdvantagePolicy(_advantage_with_ties(), tol=0.5, seed=0)
    greedy.save(tmp_path / "g")
    back = TabularPolicy.load(tmp_path / "g", seed=0)  # the base class reads either kind
    assert type(back) is GreedyAdvantagePolicy and back.tol == 0.5
    np.testing.assert_array_equal(back.advantage, greedy.advantage)
    np.testing.assert_array_equal(back.probabilities, greedy.probabilities)
    plain = TabularPolicy(np.full((3, 2), 0.5))
    plain.save(tmp_path / "p")
    assert type(TabularPolicy.load(tmp_path / "p")) is TabularPolicy
    with pytest.raises(ValueError, match="holds a 'TabularPolicy', expected GreedyAdvantagePolicy"):
        GreedyAdvantagePolicy.load(tmp_path / "p")
    (tmp_path / "p" / "arrays.npz").write_bytes(b"")
    with pytest.raises(ValueError, match=r"arrays\.npz: empty file"):
        TabularPolicy.load(tmp_path / "p")
