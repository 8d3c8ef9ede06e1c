"""The segment source of the neural comparison: random rollouts, or the oracle's with ε random actions."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from rlhf.experiments.neural import NeuralConfig, Oracle, collect_segment_pairs, make_env
from rlhf.rollouts import RolloutSegments


class AlwaysRight:
    """An 'oracle' that always pushes right (action 1): a policy with SB3's predict, and advantages."""

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = False
    ) -> tuple[NDArray[np.int64], Any]:
        return np.ones(np.asarray(observation).shape[0], dtype=np.int64), state

    def transition_advantages(self, segments: RolloutSegments) -> NDArray[np.float64]:
        return np.where(segments.actions == 1, 0.0, -1.0)


def _actions(config: NeuralConfig, oracle: Oracle, seed: int) -> NDArray[Any]:
    first, second = collect_segment_pairs(config, make_env(config), oracle, seed)
    assert first.metadata["segment_policy"] == config.segment_policy
    both = np.concatenate([first.actions, second.actions])
    absorbing = np.concatenate([first.absorbing, second.absorbing])
    return both[~absorbing]  # actions in the absorbing state are uniformly random by construction


@pytest.mark.parametrize(("epsilon", "low", "high"), [(0.0, 1.0, 1.0), (0.5, 0.7, 0.8), (1.0, 0.45, 0.55)])
def test_oracle_segments_mix_in_epsilon_random_actions(epsilon: float, low: float, high: float) -> None:
    config = NeuralConfig("CartPole-v1", n_pairs=400, segment_policy="oracle", segment_epsilon=epsilon)
    share_right = _actions(config, Oracle(AlwaysRight(), "dqn", None), seed=0).mean()
    # P(right) = (1 - ε) + ε / 2 with 2 actions
    assert low <= share_right <= high


def test_same_seed_same_segments_and_another_seed_other_ones() -> None:
    config = NeuralConfig("CartPole-v1", n_pairs=200, segment_policy="oracle", segment_epsilon=0.5)
    oracle = Oracle(AlwaysRight(), "dqn", None)
    env = make_env(config)
    a = collect_segment_pairs(config, env, oracle, 3)[0]
    b = collect_segment_pairs(config, make_env(config), oracle, 3)[0]
    c = collect_segment_pairs(config, make_env(config), oracle, 4)[0]
    assert np.array_equal(a.observations, b.observations) and np.array_equal(a.actions, b.actions)
    assert not np.array_equal(a.observations, c.observations)


def test_random_segments_ignore_the_oracle_policy() -> None:
    config = NeuralConfig("CartPole-v1", n_pairs=400)
    share_right = _actions(config, Oracle(AlwaysRight(), "dqn", None), seed=0).mean()
    assert 0.45 <= share_right <= 0.55


def test_an_oracle_that_is_not_a_policy_is_refused() -> None:
    class AdvantagesOnly:
        def transition_advantages(self, segments: RolloutSegments) -> NDArray[np.float64]:
            return np.zeros(segments.actions.shape)

    config = NeuralConfig("CartPole-v1", n_pairs=10, segment_policy="oracle", segment_epsilon=0.1)
    with pytest.raises(ValueError, match="--segment-policy oracle: the dqn oracle is not a policy"):
        collect_segment_pairs(config, make_env(config), Oracle(AdvantagesOnly(), "dqn", None), 0)
