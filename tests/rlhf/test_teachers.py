"""Synthetic teachers on rollout segments: the maths against the tabular labelers, BPref irrationalities,
the exact and DQN advantage oracles."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import scipy.sparse as sp

from rlhf.labelers import PartialReturnLabeler, RegretLabeler
from rlhf.planning import DEFAULT_GAMMA, value_iteration
from rlhf.rollouts import RolloutSegments, collect_pairs
from rlhf.teachers import (
    DQNAdvantageOracle,
    PartialReturnTeacher,
    RegretTeacher,
    TabularAdvantageOracle,
    Teacher,
    label_pairs,
    train_dqn_oracle,
)
from rlhf.types import as_tabular_mdp


@pytest.fixture(scope="module")
def grid_pairs(mdps) -> tuple[gym.Env, RolloutSegments, RolloutSegments]:
    """3000 same-start pairs of random rollouts in the conftest's slippery gridworld (one-hot observations)."""
    env = mdps.make_grid_env(slip=0.1, observation="one_hot")
    first, second = collect_pairs(env, None, 3000, np.random.default_rng(0))
    return env, first, second


def hand_segments(g: np.ndarray) -> RolloutSegments:
    """Segments whose rewards are ``g (N, L)`` (no termination)."""
    n, length = g.shape
    return RolloutSegments(
        np.zeros((n, length + 1)), np.zeros((n, length), np.int64), g, np.zeros((n, length), bool),
        np.zeros((n, length), bool), 2,
    )  # fmt: skip


def test_regret_teacher_gives_the_tabular_labelers_labels(grid_pairs) -> None:
    env, first, second = grid_pairs
    mdp = env.unwrapped.mdp
    oracle = TabularAdvantageOracle.from_mdp(env.unwrapped)
    tab1, tab2 = first.to_segments(), second.to_segments()
    labels = RegretTeacher(oracle=oracle)(first, second)
    np.testing.assert_array_equal(labels, RegretLabeler.from_mdp(mdp)(tab1, tab2))
    assert set(np.unique(labels)) == {0.0, 0.5, 1.0}
    stochastic = RegretTeacher(oracle=oracle, noise="stochastic", beta=0.5)
    ref = RegretLabeler.from_mdp(mdp, noise="stochastic", beta=0.5)
    np.testing.assert_array_equal(
        stochastic(first, second, np.random.default_rng(7)), ref(tab1, tab2, rng=np.random.default_rng(7))
    )
    np.testing.assert_allclose(stochastic.probabilities(first, second), ref.probabilities(tab1, tab2))
    # Eq. 5: the score is minus the regret, ≤ 0, and 0 on absorbing transitions.
    g = oracle.transition_advantages(first)
    assert g.max() <= 1e-9 and np.all(g[first.absorbing] == 0)
    np.testing.assert_allclose(
        RegretTeacher(oracle=oracle).scores(first), RegretLabeler.from_mdp(mdp).scores(tab1)
    )


def test_partial_return_teacher_gives_the_tabular_labelers_labels(grid_pairs) -> None:
    env, first, second = grid_pairs
    ref = PartialReturnLabeler.from_mdp(env.unwrapped.mdp)
    np.testing.assert_array_equal(
        PartialReturnTeacher()(first, second), ref(first.to_segments(), second.to_segments())
    )
    np.testing.assert_allclose(PartialReturnTeacher().scores(first), first.returns())


def test_myopic_discount_weights_later_transitions_more() -> None:
    # First: +1 early; second: +0.9 late. Undiscounted the first wins; myopic (γ = 0.5) the second.
    first = hand_segments(np.array([[1.0, 0.0, 0.0]]))
    second = hand_segments(np.array([[0.0, 0.0, 0.9]]))
    assert PartialReturnTeacher()(first, second)[0] == 1.0
    myopic = PartialReturnTeacher(myopic_gamma=0.5)
    assert myopic(first, second)[0] == 0.0
    np.testing.assert_allclose(myopic.myopic_scores(first), [0.25])  # weight γ^(L−1−t) = 0.25 at t = 0
    np.testing.assert_allclose(myopic.scores(first), [1.0])


def test_mistakes_flip_labels_at_the_given_rate() -> None:
    rng = np.random.default_rng(0)
    g1 = rng.normal(size=(20_000, 3))
    g2 = g1 + np.where(rng.random((20_000, 1)) < 0.5, 1.0, -1.0)
    first, second = hand_segments(g1), hand_segments(g2)
    clean = PartialReturnTeacher()(first, second)
    noisy = PartialReturnTeacher(mistake_rate=0.2)(first, second, np.random.default_rng(1))
    assert abs(np.mean(noisy != clean) - 0.2) < 0.015
    np.testing.assert_array_equal(noisy[noisy != clean], 1 - clean[noisy != clean])
    np.testing.assert_array_equal(PartialReturnTeacher(mistake_rate=1.0)(first, second, rng), 1 - clean)
    with pytest.raises(ValueError, match="need an rng"):
        PartialReturnTeacher(mistake_rate=0.1)(first, second)


def test_equal_and_skip_thresholds() -> None:
    g1 = np.array([[1.0, 1.0], [0.2, 0.0], [3.0, 0.0], [-1.0, -2.0]])
    g2 = np.array([[1.0, 1.5], [0.0, 0.0], [0.0, 0.0], [-4.0, 0.0]])
    first, second = hand_segments(g1), hand_segments(g2)  # S1 = 2, 0.2, 3, -3; S2 = 2.5, 0, 0, -4
    np.testing.assert_array_equal(PartialReturnTeacher()(first, second), [0, 1, 1, 1])
    equal = PartialReturnTeacher(equal_threshold=0.6)(first, second)
    np.testing.assert_array_equal(equal, [0.5, 0.5, 1, 1])
    skip = PartialReturnTeacher(skip_threshold=0.5)(first, second)  # skip when max(S1, S2) <= 0.5
    np.testing.assert_array_equal(np.isnan(skip), [False, True, False, True])
    # Equal wins over a mistake; skipped pairs stay skipped.
    both = PartialReturnTeacher(equal_threshold=0.6, mistake_rate=1.0, skip_threshold=0.5)
    np.testing.assert_array_equal(both(first, second, np.random.default_rng(0)), [0.5, np.nan, 0, np.nan])
    prefs = label_pairs(first, second, both, np.random.default_rng(0), {"run": 1})
    assert len(prefs) == 2 and prefs.metadata["n_skipped"] == 2 and prefs.metadata["n_asked"] == 4
    assert prefs.metadata["teacher"] == "partial_return" and prefs.metadata["run"] == 1
    np.testing.assert_array_equal(prefs.labels, [0.5, 0.0])


def test_irrationalities_compose_with_the_regret_model(grid_pairs) -> None:
    env, first, second = grid_pairs
    oracle = TabularAdvantageOracle.from_mdp(env.unwrapped)
    teacher = RegretTeacher(oracle=oracle, skip_threshold=-2.0, equal_threshold=1.0, myopic_gamma=0.9)
    labels = teacher(first, second)
    regret1, regret2 = -teacher.scores(first), -teacher.scores(second)
    np.testing.assert_array_equal(np.isnan(labels), np.minimum(regret1, regret2) >= 2.0)
    answered = ~np.isnan(labels)
    close = np.abs(regret1 - regret2) < 1.0
    assert np.all(labels[answered & close] == 0.5)
    assert isinstance(teacher, Teacher)


def test_teacher_arguments_are_checked() -> None:
    for kwargs, message in [
        ({"noise": "loud"}, "noise must be one of"),
        ({"beta": 0.0}, "beta must be a finite number > 0"),
        ({"myopic_gamma": 0.0}, r"myopic_gamma must be in \(0, 1\]"),
        ({"mistake_rate": 1.5}, r"mistake_rate must be a probability in \[0, 1\]"),
        ({"equal_threshold": -1.0}, "equal_threshold must be a finite number >= 0"),
        ({"skip_threshold": float("nan")}, "skip_threshold must be a finite number or None"),
    ]:
        with pytest.raises(ValueError, match=message):
            PartialReturnTeacher(**kwargs)
    with pytest.raises(TypeError, match="oracle must have transition_advantages"):
        RegretTeacher(oracle=np.zeros((3, 2)))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="optimal advantages must be <= 0"):
        TabularAdvantageOracle(np.ones((3, 2)))
    cart_first, cart_second = collect_pairs(gym.make("CartPole-v1"), None, 5, np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"no tabular states.*use a DQNAdvantageOracle"):
        RegretTeacher(oracle=TabularAdvantageOracle(np.zeros((3, 2))))(cart_first, cart_second)


def test_exact_oracle_reads_the_declared_members(mdps) -> None:
    """Value iteration on the reward matrix where declared (else φ̄ w), the sparse transitions where
    declared (the dense ones are then never read), or an ``MDPArrays``: one answer."""
    mdp = mdps.grid_mdp(slip=0.1)
    expected = value_iteration(mdp.transition_matrix, mdp.reward_matrix, mdp.terminal_mask, DEFAULT_GAMMA)
    n = mdp.n_states

    class Sparse:
        transition_sparse = sp.csr_matrix(mdp.transition_matrix.reshape(-1, n))
        reward_matrix = mdp.reward_matrix
        terminal_mask = mdp.terminal_mask
        initial_state_dist = mdp.initial_state_dist
        reward_weights = mdp.reward_weights

        @property
        def transition_matrix(self):
            raise AssertionError("dense transitions read")

        @property
        def feature_matrix(self):
            raise AssertionError("dense features read")

    class WeightsOnly:  # no reward_matrix: φ̄ w from the feature tensor and the weights
        transition_matrix = mdp.transition_matrix
        feature_matrix = mdp.feature_matrix
        terminal_mask = mdp.terminal_mask
        initial_state_dist = mdp.initial_state_dist
        reward_weights = mdp.reward_weights

    for source in (mdp, Sparse(), WeightsOnly(), as_tabular_mdp(mdp)):
        oracle = TabularAdvantageOracle.from_mdp(source)  # type: ignore[arg-type]
        np.testing.assert_allclose(oracle.advantages, expected.advantages, atol=1e-9)
    assert not TabularAdvantageOracle.from_mdp(mdp).advantages.flags.writeable


def test_dqn_oracle_cache_round_trips(mdps, tmp_path: Path) -> None:
    kwargs = {"observation": "one_hot", "max_episode_steps": 30}
    params = {
        "learning_starts": 50,
        "train_freq": 4,
        "target_update_interval": 50,
        "policy_kwargs": {"net_arch": [16]},
    }
    run = tmp_path / "oracle"
    oracle = train_dqn_oracle(
        mdps.GRID_ENV_ID, run, seed=3, total_timesteps=400, env_kwargs=kwargs,
        hyperparameters=params, n_eval_episodes=3, device="cpu",
    )  # fmt: skip
    config = json.loads((run / "config.json").read_text())
    assert config["settings"]["total_timesteps"] == 400 and config["settings"]["env_kwargs"] == kwargs
    assert oracle.mean_return == config["mean_return"] and (run / "model.zip").exists()
    assert not list(run.glob(".*.tmp*"))  # neither the model's temp file nor the checkpoints' folder
    assert config["settings"]["checkpoint"] == "best"
    env = gym.make(mdps.GRID_ENV_ID, **kwargs)
    obs = env.unwrapped.state_observations()
    adv = oracle.advantages(obs)
    assert adv.shape == (20, 4) and np.all(adv <= 0)
    np.testing.assert_array_equal(adv.max(axis=1), 0.0)  # max_a A*(s, a) = 0 in every state
    # Same settings: loaded, not retrained (same Q); other settings: refused.
    again = train_dqn_oracle(
        mdps.GRID_ENV_ID, run, seed=3, total_timesteps=400, env_kwargs=kwargs,
        hyperparameters=params, n_eval_episodes=3, device="cpu",
    )  # fmt: skip
    np.testing.assert_allclose(again.q_values(obs), oracle.q_values(obs), rtol=1e-6)
    np.testing.assert_allclose(
        DQNAdvantageOracle.load(run, device="cpu").q_values(obs), oracle.q_values(obs), rtol=1e-6
    )
    with pytest.raises(ValueError, match=r"other settings \(differing: \['total_timesteps'\]\)"):
        train_dqn_oracle(
            mdps.GRID_ENV_ID,
            run,
            seed=3,
            total_timesteps=500,
            env_kwargs=kwargs,
            hyperparameters=params,
            n_eval_episodes=3,
        )
    with pytest.raises(ValueError, match="checkpoint must be 'best' or 'last'"):
        train_dqn_oracle(mdps.GRID_ENV_ID, tmp_path / "other", checkpoint="first")
    # As a regret teacher's oracle: A* of the taken actions, 0 on absorbing transitions.
    first, second = collect_pairs(env, None, 200, np.random.default_rng(0))
    g = oracle.transition_advantages(first)
    assert g.max() <= 0 and np.all(g[first.absorbing] == 0)
    labels = RegretTeacher(oracle=oracle)(first, second)
    assert set(np.unique(labels)) <= {0.0, 0.5, 1.0}
    actions, _ = oracle.predict(obs, deterministic=True)
    np.testing.assert_array_equal(actions, np.argmax(oracle.q_values(obs), axis=1))
    (run / "config.json").write_text("{" * 10)
    with pytest.raises(ValueError, match=r"config\.json: not valid JSON"):
        DQNAdvantageOracle.load(run)


@pytest.mark.slow
def test_dqn_oracle_solves_cartpole(tmp_path: Path) -> None:
    oracle = train_dqn_oracle("CartPole-v1", tmp_path / "cartpole", seed=0, device="cpu")
    assert oracle.mean_return is not None and oracle.mean_return >= 400  # 500 is the maximum
    first, second = collect_pairs(gym.make("CartPole-v1"), oracle, 500, np.random.default_rng(0), epsilon=0.3)
    labels = RegretTeacher(oracle=oracle)(first, second)
    assert 0.2 < np.mean(labels == 1.0) < 0.8
