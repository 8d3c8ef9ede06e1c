"""Neural learners of r̂ and Â* (rlhf.learners.neural, rlhf.models.neural): known answers on hand-made
envs, shapes, gradients, seeds, bad input."""

from __future__ import annotations

import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from rlhf.learners.neural import (
    GreedyActionPolicy,
    NeuralAdvantageLearner,
    NeuralRegretLearner,
    NeuralRewardLearner,
    discrete_actions,
)
from rlhf.models import PairBatch
from rlhf.models.neural import BellmanRegretScore, ScoreEnsemble, member_differences
from rlhf.models.rollout_batch import ObservationEncoder, RolloutBatch, rollout_pairs
from rlhf.rollouts import collect_pairs, project_policy
from rlhf.teachers import PartialReturnTeacher, RegretTeacher, TabularAdvantageOracle, label_pairs

sys.path.insert(0, str(Path(__file__).parent))
from neural_envs import Corridor, Grid

FAST = {"device": "cpu", "num_threads": 1, "n_epochs": 60, "patience": 8}


def _regret_prefs(env: gym.Env, oracle_table: np.ndarray, n: int, seed: int = 0):  # type: ignore[no-untyped-def]
    first, second = collect_pairs(env, None, n, np.random.default_rng(seed))
    return label_pairs(first, second, RegretTeacher(oracle=TabularAdvantageOracle(oracle_table)))


@pytest.fixture(scope="module")
def grid_prefs():  # type: ignore[no-untyped-def]
    env = Grid()
    return env, _regret_prefs(env, env.optimal_advantages(), 3000)


# ----------------------------------------------------------------------------- encoder and batches


def test_encoder_box_flattens_and_discrete_is_one_hot() -> None:
    box = ObservationEncoder.from_space(gym.spaces.Box(0, 1, (2, 3)))
    assert box.dim == 6 and box.encode(np.ones((4, 5, 2, 3))).shape == (4, 5, 6)
    disc = ObservationEncoder.from_space(gym.spaces.Discrete(3))
    np.testing.assert_array_equal(disc.encode(np.array([[2, 0]])), [[[0, 0, 1], [1, 0, 0]]])
    with pytest.raises(ValueError, match=r"Discrete indices in 0\.\.2"):
        disc.encode(np.array([3]))
    with pytest.raises(ValueError, match=r"expected shape \(\.\.\., \(2, 3\)\)"):
        box.encode(np.ones((4, 6)))


@pytest.mark.parametrize(
    "space",
    [
        gym.spaces.Dict({"a": gym.spaces.Discrete(2)}),
        gym.spaces.MultiDiscrete([2, 3]),
        gym.spaces.Box(0, 1, (0,)),
    ],
)
def test_unsupported_observation_space_is_one_line(space: gym.Space) -> None:
    with pytest.raises(ValueError, match=r"Box .flattened. or a Discrete .one-hot.") as e:
        ObservationEncoder.from_space(space)
    assert "\n" not in str(e.value)


def test_continuous_actions_refused_with_what_works() -> None:
    with pytest.raises(ValueError, match=r"expected a Discrete action space.*SAC or PPO") as e:
        discrete_actions(gym.spaces.Box(-1, 1, (2,)))
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="expected a Discrete action space"):
        NeuralRewardLearner(gym.spaces.Box(0, 1, (2,)), gym.spaces.Box(-1, 1, (2,)))


def test_rollout_batch_carries_terminations_and_mask() -> None:
    env = Corridor(4)
    first, second = collect_pairs(env, None, 200, np.random.default_rng(0))
    prefs = label_pairs(first, second, PartialReturnTeacher())
    pairs = rollout_pairs(prefs, ObservationEncoder.from_space(env.observation_space))
    batch = pairs.first
    assert isinstance(batch, RolloutBatch) and batch.observations.shape == (len(prefs), 3, 1)
    np.testing.assert_array_equal(batch.mask.numpy(), ~prefs.first.absorbing)
    assert batch.terminated is not None
    np.testing.assert_array_equal(batch.terminated.numpy(), prefs.first.terminated)
    sub = batch[torch.tensor([0, 2])]
    assert isinstance(sub, RolloutBatch) and sub.terminated is not None and sub.terminated.shape == (2, 3)


# ----------------------------------------------------------------------------- the regret model


def _random_batch(n: int, length: int, d: int, terminal_last: bool = False) -> RolloutBatch:
    gen = torch.Generator().manual_seed(1)
    obs = torch.rand(n, length + 1, d, generator=gen)
    term = torch.zeros(n, length, dtype=torch.float64)
    if terminal_last:
        term[:, -1] = 1.0
    return RolloutBatch(
        obs[:, :-1],
        torch.randint(0, 3, (n, length), generator=gen),
        obs[:, 1:],
        torch.ones(n, length, dtype=torch.float64),
        None,
        term,
    )


@pytest.mark.parametrize("terminal_last", [False, True])
def test_bellman_regret_telescopes_at_gamma_one(terminal_last: bool) -> None:
    # Σ_t [r̂ + Ṽ(s_{t+1}) − Ṽ(s_t)] = Σ r̂ + Ṽ(s_L) − Ṽ(s_0): Eq. 3 (−regret_d) with Ṽ* = max_a Q;
    # when the segment ends in a terminal state, Ṽ(s_L) = 0.
    model = BellmanRegretScore(4, 3, (8,), gamma=1.0)
    batch = _random_batch(5, 3, 4, terminal_last)
    with torch.no_grad():
        score = model.segment_scores(batch)
        obs = batch.all_observations()
        r = model.action_scores(obs[:, :-1]).gather(-1, batch.actions[..., None])[..., 0].sum(1)
        v = model.q_values(obs).max(-1).values
        end = torch.zeros(5) if terminal_last else v[:, -1]
        expected = r + end - v[:, 0]
    torch.testing.assert_close(score, expected.double(), rtol=1e-5, atol=1e-5)


def test_bellman_penalty_is_zero_when_q_is_consistent_and_gradients_reach_both_networks() -> None:
    model = BellmanRegretScore(2, 2, (4,), gamma=0.5)
    batch = _random_batch(6, 2, 2, terminal_last=True)
    batch = RolloutBatch(
        batch.observations, batch.actions % 2, batch.next_observations, batch.mask, None, batch.terminated
    )
    pairs = PairBatch(batch, batch[torch.arange(5, -1, -1)], torch.full((6,), 0.5, dtype=torch.float64))
    diff, penalty = model.difference_and_penalty(pairs)
    assert diff.shape == (6,) and penalty.ndim == 0 and float(penalty.detach()) > 0
    (diff.sum() + penalty).backward()
    for net in (model.reward, model.q):
        assert all(p.grad is not None and bool(p.grad.abs().sum() > 0) for p in net.parameters())
    # a one-step problem: Q = r̂ on terminating transitions makes the residual vanish
    one = RolloutBatch(
        batch.observations[:, :1],
        batch.actions[:, :1],
        batch.next_observations[:, :1],
        batch.mask[:, :1],
        None,
        torch.ones(6, 1, dtype=torch.float64),
    )
    model.q.load_state_dict(model.reward.state_dict())
    _, zero = model.difference_and_penalty(PairBatch(one, one, torch.full((6,), 0.5, dtype=torch.float64)))
    assert float(zero.detach()) == pytest.approx(0.0, abs=1e-12)


def test_score_difference_is_antisymmetric() -> None:
    model = ScoreEnsemble(
        [BellmanRegretScore(4, 3, (8,), generator=torch.Generator().manual_seed(i)) for i in range(2)]
    )
    a, b = _random_batch(4, 3, 4), _random_batch(4, 3, 4, True)
    labels = torch.full((4,), 0.5, dtype=torch.float64)
    d1, p1 = member_differences(model, PairBatch(a, b, labels))
    d2, p2 = member_differences(model, PairBatch(b, a, labels))
    assert d1.shape == (2, 4)
    torch.testing.assert_close(d1, -d2)
    torch.testing.assert_close(p1, p2)


# ----------------------------------------------------------------------------- learning: known answers


def test_greedy_advantage_is_optimal_on_the_corridor() -> None:
    env = Corridor(8)
    prefs = _regret_prefs(env, env.optimal_advantages(), 2000)
    learner = NeuralAdvantageLearner(env.observation_space, env.action_space, seed=0, **FAST).learn(prefs)
    actions, _ = learner.greedy_policy().predict(env.state_observations()[:-1])
    np.testing.assert_array_equal(actions, 1)  # right everywhere
    adv = learner.action_values(env.state_observations()[:-1])
    assert np.all(adv[:, 1] > adv[:, 0])


def test_greedy_advantage_near_optimal_on_a_grid_evaluated_exactly(grid_prefs) -> None:  # type: ignore[no-untyped-def]
    env, prefs = grid_prefs
    learner = NeuralAdvantageLearner(env.observation_space, env.action_space, seed=0, **FAST).learn(prefs)
    table = project_policy(learner.greedy_policy(), env.state_observations(), 4)
    assert env.evaluator().scaled_return(table) >= 0.9
    assert learner.best_epoch_ >= 1 and learner.best_val_loss_ is not None


def test_regret_learner_reward_and_q_policy_near_optimal(grid_prefs) -> None:  # type: ignore[no-untyped-def]
    env, prefs = grid_prefs
    # fitted to convergence (early stopping): the 60-epoch cap of FAST left the fit unconverged, and
    # whether greedy Q then terminated depended on float rounding (it did on 2 of seeds 0–3); with
    # these settings seeds 0–3 all reach 1.0
    settings = {**FAST, "n_epochs": 200, "learning_rate": 3e-3}
    learner = NeuralRegretLearner(env.observation_space, env.action_space, gamma=1.0, seed=0, **settings)
    learner.learn(prefs)
    ev = env.evaluator()
    table = project_policy(learner.greedy_q_policy(), env.state_observations(), 4)
    assert ev.scaled_return(table) >= 0.9
    # r̂ itself (identified only up to potential shaping under regret): planning on it is near-optimal
    r_hat = learner.action_values(env.state_observations()) * (~env.terminal)[:, None]
    assert ev.scaled_return(ev.policy_for_reward(r_hat)) >= 0.9


def test_partial_return_reward_ranks_the_goal_transition_first() -> None:
    env = Corridor(6)
    first, second = collect_pairs(env, None, 1500, np.random.default_rng(2))
    prefs = label_pairs(first, second, PartialReturnTeacher())
    learner = NeuralRewardLearner(env.observation_space, env.action_space, seed=0, **FAST).learn(prefs)
    r = learner.action_values(env.state_observations()[:-1])
    assert np.argmax(r.reshape(-1)) == (env.n - 2) * 2 + 1  # (cell n−2, right) enters the goal


# ----------------------------------------------------------------------------- machinery


def test_same_seed_same_bytes_other_seed_other_model() -> None:
    env = Corridor(5)
    first, second = collect_pairs(env, None, 300, np.random.default_rng(0))
    prefs = label_pairs(first, second, PartialReturnTeacher())
    kw = {**FAST, "n_epochs": 5}
    obs = env.state_observations()
    a = (
        NeuralRewardLearner(env.observation_space, env.action_space, seed=3, **kw)
        .learn(prefs)
        .action_values(obs)
    )
    b = (
        NeuralRewardLearner(env.observation_space, env.action_space, seed=3, **kw)
        .learn(prefs)
        .action_values(obs)
    )
    c = (
        NeuralRewardLearner(env.observation_space, env.action_space, seed=4, **kw)
        .learn(prefs)
        .action_values(obs)
    )
    assert a.tobytes() == b.tobytes() and a.tobytes() != c.tobytes()


def test_ensemble_mean_and_spread() -> None:
    env = Corridor(5, discrete=True)
    first, second = collect_pairs(env, None, 400, np.random.default_rng(0))
    prefs = label_pairs(first, second, PartialReturnTeacher())
    learner = NeuralRewardLearner(
        env.observation_space, env.action_space, n_members=3, seed=0, **{**FAST, "n_epochs": 10}
    )
    learner.learn(prefs)
    obs = np.arange(5)
    assert isinstance(learner.model, ScoreEnsemble) and len(learner.model) == 3
    with torch.no_grad():
        each = learner.model.member_action_scores(learner.encoder.tensor(obs)).double().numpy()
    np.testing.assert_allclose(learner.action_values(obs), each.mean(axis=0), rtol=1e-6)
    np.testing.assert_allclose(learner.action_value_std(obs), each.std(axis=0), rtol=1e-5, atol=1e-7)
    assert learner.action_value_std(obs).max() > 0
    p = learner.predict_proba(prefs)
    assert p.shape == (len(prefs),) and np.all((p > 0) & (p < 1))


def test_early_stopping_keeps_the_best_held_out_parameters() -> None:
    env = Corridor(6)
    first, second = collect_pairs(env, None, 600, np.random.default_rng(0))
    noisy = label_pairs(
        first, second, PartialReturnTeacher(noise="stochastic", beta=0.3), np.random.default_rng(1)
    )
    learner = NeuralRewardLearner(
        env.observation_space,
        env.action_space,
        seed=0,
        device="cpu",
        n_epochs=300,
        patience=3,
        learning_rate=1e-2,
    ).learn(noisy)
    assert learner.epochs_done_ < 300  # stopped early
    assert learner.epochs_done_ == learner.best_epoch_ + 3
    best = min(h["val_loss"] for h in learner.history_)
    assert learner.best_val_loss_ == pytest.approx(best)
    assert learner.pair_epochs_per_second_ > 0


def test_bad_settings_are_one_line() -> None:
    space, acts = gym.spaces.Box(0, 1, (1,)), gym.spaces.Discrete(2)
    for kw, msg in [
        ({"n_members": 0}, "n_members"),
        ({"validation_fraction": 1.0}, "validation_fraction"),
        ({"device": "nonsense"}, "device"),
    ]:
        with pytest.raises(ValueError, match=msg):
            NeuralRewardLearner(space, acts, **kw)  # type: ignore[arg-type]


def test_greedy_policy_meets_sb3_predict_contract() -> None:
    env = Corridor(6)
    prefs = _regret_prefs(env, env.optimal_advantages(), 1500)
    learner = NeuralAdvantageLearner(env.observation_space, env.action_space, seed=0, **FAST).learn(prefs)
    policy = learner.greedy_policy()
    assert isinstance(policy, GreedyActionPolicy)
    single, state = policy.predict(env.state_observations()[0], deterministic=True)
    assert single.shape == () and state is None
    venv = DummyVecEnv([lambda: Monitor(Corridor(6))])
    venv.seed(0)
    mean, _ = evaluate_policy(policy, venv, n_eval_episodes=10)
    # going right from any start: (goal − steps + 1); the best start is one step away (10), the worst 5
    assert 5.0 <= mean <= 10.0


@pytest.mark.parametrize("kind", ["mlp", "bellman", "ensemble"])
def test_packed_pairs_score_what_the_pair_batch_scores(grid_prefs, kind: str) -> None:  # type: ignore[no-untyped-def]
    from rlhf.models import MLPScore
    from rlhf.models.neural import PackedPairs

    env, prefs = grid_prefs
    encoder = ObservationEncoder.from_space(env.observation_space)
    pairs = rollout_pairs(prefs, encoder)
    gen = torch.Generator().manual_seed(5)
    make = {
        "mlp": lambda: MLPScore(encoder.dim, 4, (8,), generator=gen, dtype=torch.float32),
        "bellman": lambda: BellmanRegretScore(encoder.dim, 4, (8,), gamma=0.9, generator=gen),
    }
    model = ScoreEnsemble([make["mlp"](), make["mlp"]()]) if kind == "ensemble" else make[kind]()
    packed = PackedPairs.from_pairs(pairs)
    diffs, penalty = model.packed_member_differences(packed)
    expected, expected_penalty = member_differences(model, pairs)
    torch.testing.assert_close(diffs, expected, rtol=0, atol=1e-12)
    torch.testing.assert_close(penalty, expected_penalty, rtol=1e-12, atol=1e-12)
    rows = torch.tensor([5, 0, 17])
    torch.testing.assert_close(model.packed_member_differences(packed.rows(rows))[0], diffs[:, rows])
    assert packed.signed_mask[:, 1].le(0).all() and len(packed) == len(prefs)
