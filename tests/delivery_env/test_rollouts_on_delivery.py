"""``rlhf.rollouts`` and ``rlhf.teachers`` on ``DeliveryEnv``: what only this domain pins down.

``rlhf``'s own rollout and teacher tests run on hand-made MDPs (``tests/rlhf/conftest.py``); these
check the domain's side of the contracts: every observation mode against the compiled MDP, the env as
a ``StartStateEnv`` and a ``TabularObservations``, the exact oracle through the env's sparse
transitions, and the segments' absorbing mask against the board's terminal cells.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import delivery_env  # noqa: F401  (registers the ids)
from delivery_env import Board, DeliveryEnv
from rlhf.evaluation import PolicyEvaluator
from rlhf.labelers import PartialReturnLabeler, RegretLabeler
from rlhf.planning import DEFAULT_GAMMA, value_iteration
from rlhf.rollouts import (
    RolloutSegments,
    StartStateEnv,
    TabularObservations,
    collect_pairs,
    collect_trajectories,
    fragment,
    project_policy,
    projected_scaled_return,
)
from rlhf.teachers import PartialReturnTeacher, RegretTeacher, TabularAdvantageOracle
from rlhf.types import SparseTransitions

# A 2 x 4 board whose goal is reached in a few steps, so episodes terminate often.
SMALL = Board.from_strings(["..~G", ".C.S"])


def small_env(**kw) -> gym.Env:
    return gym.make("delivery_env/Delivery-v0", board=SMALL, **kw)


def check_dynamics(seg: RolloutSegments, env: DeliveryEnv) -> None:
    """Every real transition follows the (deterministic) MDP; absorbing ones follow SPEC §1."""
    mdp = env.mdp
    s, a, s2 = seg.states[:, :-1], seg.actions, seg.states[:, 1:]
    real = ~seg.absorbing
    np.testing.assert_array_equal(s2[real], mdp.next_states[s[real], a[real], 0])
    np.testing.assert_array_equal(seg.infos["features"][real], mdp.next_features[s[real], a[real], 0])
    np.testing.assert_allclose(seg.rewards, seg.infos["features"] @ mdp.reward_weights)
    np.testing.assert_array_equal(seg.terminated, real & mdp.terminal_mask[s2])
    assert np.all(mdp.terminal_mask[s[seg.absorbing]]) and np.all(s2[seg.absorbing] == s[seg.absorbing])
    assert np.all(seg.rewards[seg.absorbing] == 0) and np.all(seg.infos["features"][seg.absorbing] == 0)
    np.testing.assert_array_equal(
        seg.observations, env.state_observations(seg.states.ravel()).reshape(seg.observations.shape)
    )


def test_delivery_env_meets_the_rollout_protocols() -> None:
    u = small_env().unwrapped
    assert isinstance(u, StartStateEnv) and isinstance(u, TabularObservations)
    assert isinstance(u, SparseTransitions)


@pytest.mark.parametrize("observation", ["index", "coordinates", "local_image"])
def test_trajectories_follow_the_env(observation: str) -> None:
    env = small_env(observation=observation)
    trajs = collect_trajectories(env, None, 300, np.random.default_rng(0))
    assert sum(len(t) for t in trajs) == 300
    assert all(t.terminated for t in trajs[:-1]) and not trajs[-1].terminated
    u = env.unwrapped
    for t in trajs:
        np.testing.assert_array_equal(t.states[1:], u.mdp.next_states[t.states[:-1], t.actions, 0])
        np.testing.assert_array_equal(t.observations, u.state_observations(t.states))
        assert u.terminal_mask[t.states[-1]] == t.terminated
        assert not u.terminal_mask[t.states[:-1]].any()
    seg = fragment(trajs, 500, np.random.default_rng(1), length=4)
    check_dynamics(seg, u)


def test_same_start_pairs_and_the_boards_absorbing_cells() -> None:
    env = small_env(slip=0.2, observation="coordinates")
    first, second = collect_pairs(env, None, 300, np.random.default_rng(2), length=3)
    assert first.metadata["pairing"] == second.metadata["pairing"] == "same_start"
    np.testing.assert_array_equal(first.states[:, 0], second.states[:, 0])
    np.testing.assert_array_equal(first.observations[:, 0], second.observations[:, 0])
    tab = first.to_segments()
    np.testing.assert_array_equal(tab.absorbing_mask(SMALL.terminal_mask.ravel()), first.absorbing)


def test_teachers_on_delivery_give_the_tabular_labelers_labels() -> None:
    """The exact oracle reads the env's sparse transitions; the labels are the tabular labelers'."""
    env = gym.make("delivery_env/Delivery-v0", slip=0.1, observation="coordinates")
    u = env.unwrapped
    first, second = collect_pairs(env, None, 2000, np.random.default_rng(0))
    oracle = TabularAdvantageOracle.from_mdp(u)
    dense = value_iteration(u.transition_matrix, u.reward_matrix, u.terminal_mask, DEFAULT_GAMMA)
    np.testing.assert_allclose(oracle.advantages, dense.advantages, atol=1e-9)
    tab1, tab2 = first.to_segments(), second.to_segments()
    np.testing.assert_array_equal(
        RegretTeacher(oracle=oracle)(first, second), RegretLabeler.from_mdp(u.mdp)(tab1, tab2)
    )
    np.testing.assert_array_equal(
        PartialReturnTeacher()(first, second), PartialReturnLabeler.from_mdp(u.mdp)(tab1, tab2)
    )


class CoordinatePolicy:
    """Reads the cell back from normalised coordinates and acts by a state table."""

    def __init__(self, actions: np.ndarray, shape: tuple[int, int]) -> None:
        self.actions, self.shape = actions, shape

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        obs = np.asarray(observation).reshape(-1, 2)
        h, w = self.shape
        s = np.rint(obs[:, 0] * (h - 1)).astype(int) * w + np.rint(obs[:, 1] * (w - 1)).astype(int)
        return self.actions[s], state


def test_projection_evaluates_a_coordinate_policy_exactly() -> None:
    env = gym.make("delivery_env/Delivery-v0", observation="coordinates")
    u = env.unwrapped
    ev = PolicyEvaluator.from_mdp(u)
    best = np.argmax(ev.optimal.q_values, axis=1)
    policy = CoordinatePolicy(best, (10, 10))
    table = project_policy(policy, u, 4, n_states=100, batch_size=7)
    np.testing.assert_array_equal(table, np.eye(4)[best])
    assert projected_scaled_return(policy, env, evaluator=ev) == pytest.approx(1.0)
    worst = CoordinatePolicy(np.argmin(ev.optimal.q_values, axis=1), (10, 10))
    assert projected_scaled_return(worst, env) < 0
    np.testing.assert_array_equal(project_policy(policy, u.state_observations(), 4), table)
