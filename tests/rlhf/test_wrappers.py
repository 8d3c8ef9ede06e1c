"""LearnedRewardWrapper: the learned reward on every (s, a), the original reward kept, vec envs."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

from rlhf.evaluation import PolicyEvaluator
from rlhf.planning import max_entropy_optimal_policy, value_iteration
from rlhf.policies import GreedyAdvantagePolicy, TabularPolicy
from rlhf.wrappers import LearnedRewardWrapper, LinearFeatureReward, RewardTable, shift_advantage


@pytest.fixture(scope="module")
def mdp(mdps):
    return mdps.grid_mdp()


@pytest.fixture(scope="module")
def make_env(mdps, mdp):
    return lambda: mdps.TabularEnv(mdp, max_episode_steps=30)


@pytest.fixture(scope="module")
def table(mdp):
    return np.random.default_rng(0).normal(size=(mdp.n_states, 4))


def _drive_every_state_action(env: gym.Env, mdp) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rewards, original rewards and features of one step from every start state and action."""
    starts = np.flatnonzero(mdp.initial_state_dist > 0)
    rewards = np.full((mdp.n_states, 4), np.nan)
    original = np.full((mdp.n_states, 4), np.nan)
    features = np.full((mdp.n_states, 4, mdp.reward_weights.size), np.nan)
    for s in starts:
        for a in range(4):
            obs, _ = env.reset(options={"start_state": int(s)})
            assert obs == s
            _, r, _, _, info = env.step(a)
            rewards[s, a] = r
            original[s, a] = info["original_reward"]
            features[s, a] = info["features"]
    return starts, rewards, original, features


@pytest.mark.parametrize("constructor", ["tabular_reward", "advantage_as_reward"])
def test_tables_give_the_table_on_every_state_action(mdp, make_env, table, constructor) -> None:
    env = getattr(LearnedRewardWrapper, constructor)(make_env(), table)
    assert isinstance(env.reward, RewardTable)
    starts, rewards, original, _ = _drive_every_state_action(env, mdp)
    np.testing.assert_array_equal(rewards[starts], table[starts])
    # The env's own reward is kept, exactly (deterministic dynamics: r(s, a) = reward_matrix).
    np.testing.assert_array_equal(original[starts], mdp.reward_matrix[starts])


def test_shifted_advantage_gives_the_shifted_table(mdp, make_env, table) -> None:
    env = LearnedRewardWrapper.shifted_advantage(make_env(), table)
    starts, rewards, original, _ = _drive_every_state_action(env, mdp)
    np.testing.assert_allclose(rewards[starts], shift_advantage(table)[starts])
    np.testing.assert_array_equal(original[starts], mdp.reward_matrix[starts])
    assert np.allclose(env.table.max(axis=1), 0.0)


def test_linear_reward_is_features_dot_weights(mdp, make_env) -> None:
    w = np.array([-0.5, 3.0, -7.0, 0.25])
    env = LearnedRewardWrapper.linear_reward(make_env(), w)
    assert isinstance(env.reward, LinearFeatureReward) and env.table is None
    starts, rewards, original, features = _drive_every_state_action(env, mdp)
    np.testing.assert_allclose(rewards[starts], features[starts] @ w)
    np.testing.assert_allclose(rewards[starts], (mdp.expected_features @ w)[starts])
    np.testing.assert_array_equal(original[starts], mdp.reward_matrix[starts])
    # With the true weights the learned reward is the true reward.
    true_env = LearnedRewardWrapper(make_env(), LinearFeatureReward(mdp.reward_weights))
    _, true_rewards, _, _ = _drive_every_state_action(true_env, mdp)
    np.testing.assert_array_equal(true_rewards[starts], original[starts])


@pytest.mark.parametrize("vec_env", ["dummy", "subproc"])
def test_wrapper_tracks_state_under_vec_envs(mdp, make_env, table, vec_env) -> None:
    """Auto-resets inside DummyVecEnv / SubprocVecEnv must not confuse the wrapper's current state."""
    fns = [lambda: LearnedRewardWrapper.tabular_reward(make_env(), table) for _ in range(3)]
    # "fork": the workers inherit the test module (a spawned worker would have to import it).
    venv = DummyVecEnv(fns) if vec_env == "dummy" else SubprocVecEnv(fns, start_method="fork")
    venv.seed(0)
    obs = venv.reset()
    rng = np.random.default_rng(0)
    n_done = 0
    for _ in range(400):
        actions = rng.integers(4, size=3)
        new_obs, rewards, dones, infos = venv.step(actions)
        np.testing.assert_allclose(rewards, table[obs, actions].astype(np.float32))
        np.testing.assert_allclose([i["original_reward"] for i in infos], mdp.reward_matrix[obs, actions])
        n_done += int(dones.sum())
        obs = new_obs
    venv.close()
    assert n_done > 0  # some episodes ended and were auto-reset


def test_wrapper_errors(mdp, make_env, table) -> None:
    with pytest.raises(TypeError, match="RewardTable or a LinearFeatureReward"):
        LearnedRewardWrapper(make_env(), table)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="shape"):
        LearnedRewardWrapper.advantage_as_reward(make_env(), table[:5])
    with pytest.raises(ValueError, match="weights"):
        LinearFeatureReward(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="NaN"):
        LearnedRewardWrapper.tabular_reward(make_env(), np.full((mdp.n_states, 4), np.nan))
    with pytest.raises(RuntimeError, match="reset"):
        LearnedRewardWrapper.advantage_as_reward(make_env(), table).step(0)
    env = LearnedRewardWrapper.linear_reward(make_env(), np.ones(3))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="features"):
        env.step(0)


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, st.tuples(st.integers(1, 8), st.integers(1, 5)), elements=st.floats(-1e3, 1e3)))
def test_shift_has_max_zero_and_keeps_the_greedy_policy(adv: np.ndarray) -> None:
    shifted = shift_advantage(adv)
    np.testing.assert_array_equal(shifted.max(axis=1), 0.0)
    np.testing.assert_array_equal(np.argmax(shifted, axis=1), np.argmax(adv, axis=1))
    np.testing.assert_allclose(
        GreedyAdvantagePolicy(shifted, tol=0).probabilities, GreedyAdvantagePolicy(adv, tol=0).probabilities
    )


def test_shift_rejects_bad_tables() -> None:
    with pytest.raises(ValueError, match="table"):
        shift_advantage(np.zeros(4))


def test_theorem_7_1_max_zero_is_what_makes_advantage_safe_as_reward(mdp) -> None:
    """Planning on A* as a reward recovers π* (max_a A* = 0); a per-state offset breaks it; shifting fixes it.

    Thesis Theorem 7.1 / Corollary 7.1: with r' = A*_r and max_a A*_r(s, a) = 0, Q*_{r'} = A*_r, so
    greedy Q*_{r'} is optimal for r. Adding c(s) > 0 to every action of a state keeps greedy-Â*
    unchanged but makes states with large c(s) worth visiting forever.
    """
    ev = PolicyEvaluator.from_mdp(mdp)
    adv = ev.optimal.advantages
    on_advantage = TabularPolicy.from_reward(mdp.transition_matrix, adv, mdp.terminal_mask)
    assert ev.scaled_return(on_advantage.probabilities) == pytest.approx(1.0)
    offset = np.random.default_rng(3).uniform(0, 5, size=(mdp.n_states, 1))
    offset_adv = adv + offset
    assert ev.scaled_return(GreedyAdvantagePolicy(offset_adv).probabilities) == pytest.approx(1.0)
    mistaken = TabularPolicy.from_reward(mdp.transition_matrix, offset_adv, mdp.terminal_mask)
    assert ev.scaled_return(mistaken.probabilities) < 0.5
    fixed = TabularPolicy.from_reward(mdp.transition_matrix, shift_advantage(offset_adv), mdp.terminal_mask)
    assert ev.scaled_return(fixed.probabilities) == pytest.approx(1.0)
    # And Q* of the shifted advantage is the advantage itself (V* = 0 everywhere).
    res = value_iteration(mdp.transition_matrix, shift_advantage(offset_adv), mdp.terminal_mask, 0.999)
    np.testing.assert_allclose(res.values, 0.0, atol=1e-9)
    np.testing.assert_array_equal(
        max_entropy_optimal_policy(res.q_values) > 0, max_entropy_optimal_policy(adv) > 0
    )
