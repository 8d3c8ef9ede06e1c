"""Learned rewards for any env and SB3 algorithm (rlhf.wrappers: RewardFunctionWrapper, LearnedRewardVecEnv,
ActionValueReward, ScoreModelReward)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from rlhf.models import MLPScore
from rlhf.wrappers import (
    ActionValueReward,
    LearnedRewardVecEnv,
    RewardFunction,
    RewardFunctionWrapper,
    ScoreModelReward,
)

sys.path.insert(0, str(Path(__file__).parent))
from neural_envs import Corridor


class TableValues:
    """action_values of a Corridor's observation x/(n−1) from a fixed (n, 2) table."""

    def __init__(self, table: np.ndarray) -> None:
        self.table = table

    def action_values(self, observations: Any) -> np.ndarray:
        obs = np.asarray(observations).reshape(-1)
        cells = np.rint(obs * (self.table.shape[0] - 1)).astype(int)
        return self.table[cells]


TABLE = np.array([[-3.0, 1.0], [-2.0, 0.5], [0.0, 4.0], [7.0, -1.0], [0.0, 0.0]])


def test_action_value_reward_and_its_shift() -> None:
    values = TableValues(TABLE)
    obs = np.array([[0.0], [0.5], [0.75]])
    acts = np.array([0, 1, 1])
    r = ActionValueReward(values)(obs, acts, obs, np.zeros(3, bool))
    np.testing.assert_array_equal(r, [-3.0, 4.0, -1.0])
    shifted = ActionValueReward(values, shift=True)
    np.testing.assert_array_equal(shifted(obs, acts, obs, np.zeros(3, bool)), [-4.0, 0.0, -8.0])
    best = TABLE[[0, 2, 3]].argmax(axis=1)
    np.testing.assert_array_equal(shifted(obs, best, obs, np.zeros(3, bool)), 0.0)  # max_a = 0
    assert isinstance(shifted, RewardFunction)
    with pytest.raises(TypeError, match="action_values"):
        ActionValueReward(object())  # type: ignore[arg-type]


def test_gym_wrapper_replaces_reward_and_keeps_the_true_one() -> None:
    env = RewardFunctionWrapper(Corridor(5), TableValues(TABLE))
    _obs, _ = env.reset(seed=0, options={"start_state": 2})
    _obs2, reward, terminated, _, info = env.step(1)
    assert reward == 4.0 and info["learned_reward"] == 4.0 and info["original_reward"] == -1.0
    _, reward, terminated, _, info = env.step(1)
    assert reward == -1.0 and terminated and info["original_reward"] == 10.0
    with pytest.raises(RuntimeError, match="reset"):
        RewardFunctionWrapper(Corridor(5), TableValues(TABLE)).step(0)


def test_vec_env_wrapper_uses_terminal_observation_and_true_reward_in_info() -> None:
    seen: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []

    def reward_fn(obs: Any, acts: Any, next_obs: Any, dones: Any) -> np.ndarray:
        seen.append((np.array(obs), np.array(acts), np.array(next_obs), np.array(dones)))
        return np.asarray(next_obs, dtype=np.float64).reshape(-1) * 100

    venv = LearnedRewardVecEnv(
        DummyVecEnv([lambda: Monitor(Corridor(3)), lambda: Monitor(Corridor(3))]), reward_fn
    )
    venv.seed(0)
    venv.reset()
    true_total, episodes = 0.0, []
    for _ in range(12):
        _obs, rewards, dones, infos = venv.step(np.array([1, 1]))
        for i, done in enumerate(dones):
            true_total += infos[i]["original_reward"]
            assert infos[i]["learned_reward"] == rewards[i]
            if done:
                assert rewards[i] == 100.0  # the terminal observation x = 1, not the reset one
                episodes.append(infos[i]["episode"]["r"])
    assert episodes and all(r in (9.0, 10.0) for r in episodes)  # Monitor reports the true return
    _, acts, next_obs, _ = seen[0]
    np.testing.assert_array_equal(acts, [1, 1])
    assert next_obs.shape == (2, 1)


def test_normalisation_divides_by_running_std_only() -> None:
    def reward_fn(obs: Any, acts: Any, next_obs: Any, dones: Any) -> np.ndarray:
        return np.full(len(acts), 5.0) + np.asarray(acts, dtype=np.float64) * 10

    venv = LearnedRewardVecEnv(DummyVecEnv([lambda: Corridor(50)] * 2), reward_fn, normalize=True)
    venv.reset()
    last = None
    for _ in range(50):
        _, last, _, _ = venv.step(np.array([0, 1]))
    assert last is not None
    ratio = last[1] / last[0]
    assert ratio == pytest.approx(3.0)  # 15 / 5: scaled, not centred
    assert 0 < last[0] < 5.0


def test_score_model_reward_reads_action_heads_of_a_torch_model() -> None:
    model = MLPScore(1, 2, (4,), generator=torch.Generator().manual_seed(0), dtype=torch.float32)
    fn = ScoreModelReward(model, gym.spaces.Box(0.0, 1.0, (1,), np.float32), shift=True)
    obs = np.array([[0.0], [1.0]], dtype=np.float32)
    with torch.no_grad():
        expected = model.action_scores(torch.tensor(obs)).double().numpy()
    r = fn(obs, np.array([0, 1]), obs, np.zeros(2, bool))
    np.testing.assert_allclose(r, expected[[0, 1], [0, 1]] - expected.max(axis=1), rtol=1e-6)
    with pytest.raises(TypeError, match="action_scores"):
        ScoreModelReward(object(), gym.spaces.Discrete(2))


def test_any_sb3_algorithm_trains_on_the_learned_reward() -> None:
    venv = LearnedRewardVecEnv(
        DummyVecEnv([lambda: Monitor(Corridor(4))]), ActionValueReward(TableValues(TABLE[:4]))
    )
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=32, n_epochs=1, seed=0, device="cpu")
    model.learn(128)
    assert model.num_timesteps >= 128
