"""Tabular Q-learning: update rule, Corollary 7.1 with A* as reward, near-optimal on a hand-made grid."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv

from rlhf.evaluation import PolicyEvaluator
from rlhf.planning import max_entropy_optimal_policy
from rlhf.policies import TabularPolicy
from rlhf.qlearning import QLearning
from rlhf.wrappers import LearnedRewardWrapper


@pytest.fixture(scope="module")
def mdp(mdps):
    return mdps.grid_mdp()


@pytest.fixture(scope="module")
def make_env(mdps, mdp):
    return lambda steps=200: mdps.TabularEnv(mdp, max_episode_steps=steps)


@pytest.fixture(scope="module")
def evaluator(mdp):
    return PolicyEvaluator.from_mdp(mdp)


class TwoStateEnv(gym.Env):
    """State 0; action 0 → state 1 with reward 1, terminated or truncated (by ``end``); action 1 stays."""

    observation_space = gym.spaces.Discrete(2)
    action_space = gym.spaces.Discrete(2)

    def __init__(self, end: str) -> None:
        self.end = end

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[int, dict]:
        super().reset(seed=seed)
        return 0, {}

    def step(self, action: int) -> tuple[int, float, bool, bool, dict]:
        if action == 0:
            return 1, 1.0, self.end == "terminated", self.end == "truncated", {}
        return 0, 0.0, False, False, {}


@pytest.mark.parametrize("end, expected", [("terminated", 1.0), ("truncated", 1.0 + 0.9 * 100.0)])
def test_terminal_does_not_bootstrap_truncation_does(end: str, expected: float) -> None:
    model = QLearning(TwoStateEnv(end), learning_rate=1.0, gamma=0.9, exploration_initial_eps=0.0, seed=0)
    model.q_table[1] = 100.0  # a value a terminal transition must ignore
    model.q_table[0] = [50.0, 0.0]  # greedy picks action 0
    model.learn(1)
    assert model.q_table[0, 0] == pytest.approx(expected)


def test_exploration_decays_per_step_globally(make_env) -> None:
    model = QLearning(make_env(), seed=0).learn(300)
    assert model.exploration_rate == pytest.approx(0.4 * 0.99**300)
    floor = QLearning(make_env(), seed=0, exploration_final_eps=0.1).learn(300)
    assert floor.exploration_rate == pytest.approx(0.1)


def test_episodes_respect_the_time_limit(make_env) -> None:
    model = QLearning(make_env(7), seed=0, exploration_initial_eps=1.0, exploration_decay=1.0).learn(2000)
    assert max(e["l"] for e in model.ep_info_buffer) <= 7
    assert model.n_episodes >= 2000 // 7
    capped = QLearning(make_env(), seed=0, max_episode_steps=5, exploration_decay=1.0).learn(500)
    assert max(e["l"] for e in capped.ep_info_buffer) <= 5


def test_corollary_7_1_true_advantage_as_reward_gives_the_optimal_set(mdp, make_env, evaluator) -> None:
    """With r = A* (max_a A* = 0), Q-learning's greedy set equals the true optimal set (Corollary 7.1)."""
    adv = evaluator.optimal.advantages
    env = LearnedRewardWrapper.advantage_as_reward(make_env(), adv)
    model = QLearning(env, seed=0).learn(30_000)
    starts = mdp.initial_state_dist > 0
    learned = model.greedy_policy(tol=1e-6).probabilities > 0
    optimal = evaluator.optimal_policy > 0
    np.testing.assert_array_equal(learned[starts], optimal[starts])
    assert evaluator.scaled_return(model.greedy_policy()) == pytest.approx(1.0)
    # Q converges to A* itself on the optimal actions (0) and is ≤ 0 elsewhere.
    assert np.all(model.q_table[starts] <= 1e-9)


def test_true_reward_reaches_near_optimal_within_budget(make_env, evaluator) -> None:
    model = QLearning(make_env(), seed=0).learn(20_000)
    assert evaluator.scaled_return(model.greedy_policy()) >= 0.9


def test_same_seed_same_q_table(make_env) -> None:
    a = QLearning(make_env(), seed=3).learn(3000).q_table
    b = QLearning(make_env(), seed=3).learn(3000).q_table
    c = QLearning(make_env(), seed=4).learn(3000).q_table
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


class StopAfter(BaseCallback):
    def __init__(self, n: int) -> None:
        super().__init__()
        self.n = n
        self.seen_keys: set[str] = set()

    def _on_step(self) -> bool:
        self.seen_keys |= set(self.locals)
        return self.n_calls < self.n


def test_callback_false_stops_training(make_env) -> None:
    callback = StopAfter(123)
    model = QLearning(make_env(), seed=0).learn(10_000, callback=callback)
    assert model.num_timesteps == 123 and callback.n_calls == 123
    assert {"action", "reward", "obs", "info"} <= callback.seen_keys
    calls = []
    QLearning(make_env(), seed=0).learn(50, callback=lambda loc, glob: calls.append(1) or len(calls) < 10)
    assert len(calls) == 10


def test_predict_contract_and_evaluate_policy(make_env) -> None:
    model = QLearning(make_env(), seed=0).learn(20_000)
    a, state = model.predict(5, deterministic=True)
    assert a.shape == () and state is None
    batch, _ = model.predict(np.arange(10), deterministic=True)
    np.testing.assert_array_equal(batch, np.argmax(model.q_table[:10], axis=1))
    mean, _ = evaluate_policy(model, make_env(), n_eval_episodes=10, warn=False)
    assert mean > 4  # V* of the start states is 5 … 10


def test_save_load_roundtrip(make_env, tmp_path: Path) -> None:
    model = QLearning(make_env(), seed=0, learning_rate=0.3).learn(2000)
    path = model.save(tmp_path / "q")
    assert sorted(p.name for p in path.iterdir()) == ["arrays.npz", "config.json"]
    assert not list(tmp_path.glob(".*tmp"))
    loaded = QLearning.load(path)
    np.testing.assert_array_equal(loaded.q_table, model.q_table)
    assert loaded.learning_rate == 0.3 and loaded.num_timesteps == 2000 and loaded.env is None
    assert loaded.n_episodes == model.n_episodes
    np.testing.assert_array_equal(
        loaded.predict(np.arange(20), deterministic=True)[0],
        model.predict(np.arange(20), deterministic=True)[0],
    )
    # Continue training on an env.
    resumed = QLearning.load(path, env=make_env())
    resumed.learn(100, reset_num_timesteps=False)
    assert resumed.num_timesteps == 2100
    # Damaged files: one clear ValueError naming the file, not a KeyError/AttributeError.
    config = path / "config.json"
    for text, match in (
        ("not json", "not valid JSON"),
        ("[1, 2]", "expected a JSON object"),
        ('{"format_version": 2, "class": "QLearning"}', "lacks n_states"),
        ('{"format_version": 1, "class": "QLearning"}', "format_version 1, expected 2"),
    ):
        config.write_text(text)
        with pytest.raises(ValueError, match=match):
            QLearning.load(path)
    with pytest.raises(ValueError, match="cannot read the saved config"):
        QLearning.load(tmp_path / "nothing")


def test_logging_to_csv_and_tensorboard(mdp, make_env, tmp_path: Path) -> None:
    env = LearnedRewardWrapper.linear_reward(make_env(), 2 * mdp.reward_weights)
    model = QLearning(env, seed=0, log_interval=5, logger=configure(str(tmp_path / "csv"), ["csv"]))
    model.learn(2000)
    lines = (tmp_path / "csv" / "progress.csv").read_text().splitlines()
    header = lines[0].split(",")
    keys = {
        "rollout/ep_rew_mean",
        "rollout/ep_true_rew_mean",
        "rollout/exploration_rate",
        "time/total_timesteps",
        "time/time_elapsed",  # SB3's key (not time/elapsed_s)
        "time/fps",
    }
    assert keys <= set(header)
    assert len(lines) > 3
    last = dict(zip(header, lines[-1].split(",")))
    # The learned reward is twice the true one: the two episode means say so.
    assert float(last["rollout/ep_rew_mean"]) == pytest.approx(2 * float(last["rollout/ep_true_rew_mean"]))
    tb = QLearning(make_env(), seed=0, tensorboard_log=tmp_path / "tb").learn(500, tb_log_name="run")
    assert list((tmp_path / "tb" / "run_1").glob("events.out.tfevents.*"))
    assert tb.num_timesteps == 500


@pytest.mark.parametrize(
    "kwargs",
    [{"learning_rate": 0.0}, {"gamma": 1.5}, {"exploration_decay": 2.0}, {"max_episode_steps": 0}],
)
def test_bad_hyper_parameters(make_env, kwargs: dict) -> None:
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        QLearning(make_env(), **kwargs)


def test_bad_budget_spaces_and_env_kinds(make_env) -> None:
    with pytest.raises(ValueError, match="total_timesteps"):
        QLearning(make_env()).learn(-1)
    with pytest.raises(ValueError, match="log_interval"):  # was a ZeroDivisionError at the first episode end
        QLearning(make_env()).learn(10, log_interval=0)
    with pytest.raises(ValueError, match="Discrete"):
        QLearning(gym.make("CartPole-v1"))
    # A vectorised env gets a clear TypeError (it used to fail inside DummyVecEnv.reset(seed=...)).
    with pytest.raises(TypeError, match=r"single gymnasium\.Env, got a vectorised DummyVecEnv"):
        QLearning(DummyVecEnv([make_env]))
    with pytest.raises(TypeError, match=r"gymnasium\.Env or an env id"):
        QLearning(object())  # type: ignore[arg-type]
    # A registered id works (Gymnasium's own FrozenLake: Discrete states and actions).
    assert QLearning("FrozenLake-v1", seed=0).learn(50).num_timesteps == 50


def test_greedy_policy_is_uniform_over_ties(make_env) -> None:
    model = QLearning(make_env(), seed=0)
    policy = model.greedy_policy()
    assert isinstance(policy, TabularPolicy)
    np.testing.assert_allclose(policy.probabilities, max_entropy_optimal_policy(np.zeros((20, 4))))
    with pytest.raises(ValueError, match="tol"):
        model.greedy_policy(tol=-1.0)
