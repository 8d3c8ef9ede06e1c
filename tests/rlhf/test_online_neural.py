"""The online loop's neural plug-ins on CartPole-v1: the ensemble's logits (known answers), warm-started
updates, refusals, the SB3 agent on the learned reward, and resume without re-asking the teacher."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

from rlhf.experiments.online_env import QNetworkOracle, load_advantage_oracle, rollout_return
from rlhf.io import write_json, write_npz
from rlhf.learners.neural import NeuralAdvantageLearner, NeuralRegretLearner, NeuralRewardLearner
from rlhf.loop import ImprovableAgent, OnlineLoop, OnlineRewardModel, query_schedule
from rlhf.online_neural import GreedyNeuralAgent, NeuralEnsemble, SB3RewardAgent
from rlhf.queries import PairScorer, UniformSelector, make_selector, mutual_information
from rlhf.rollouts import RolloutSegments, collect_pairs
from rlhf.teachers import RegretTeacher

# A hand-made CartPole "Q-network" (no hidden layer): Q(o, right) − Q(o, left) = 2 (θ + 0.5 θ̇), the
# classic balancing rule (push towards the side the pole falls to); greedy on it balances for long.
BALANCE_W = np.array([[0.0, 0.0], [0.0, 0.0], [-1.0, 1.0], [-0.5, 0.5]], dtype=np.float32)


def write_balance_oracle(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    write_npz(folder / "q_net.npz", w0=BALANCE_W, b0=np.zeros(2, np.float32))
    write_json(
        folder / "oracle.json",
        {"format": "peers.q_mlp", "format_version": 1, "obs_dim": 4, "n_actions": 2, "hidden": [],
         "activation": "relu", "env_id": "CartPole-v1"},
    )  # fmt: skip
    return folder


@pytest.fixture(scope="module")
def cartpole() -> gym.Env[Any, Any]:
    return gym.make("CartPole-v1")


@pytest.fixture(scope="module")
def oracle(tmp_path_factory: pytest.TempPathFactory, cartpole: gym.Env[Any, Any]) -> Any:
    return load_advantage_oracle(write_balance_oracle(tmp_path_factory.mktemp("oracle")), cartpole)


@pytest.fixture(scope="module")
def pairs(cartpole: gym.Env[Any, Any]) -> tuple[RolloutSegments, RolloutSegments]:
    return collect_pairs(cartpole, None, 120, np.random.default_rng(0), length=3, pairing="random")


def test_balance_oracle_is_an_oracle_and_a_good_policy(oracle: Any, pairs: Any) -> None:
    assert isinstance(oracle, QNetworkOracle)
    adv = oracle.transition_advantages(pairs[0])
    assert adv.shape == (120, 3) and adv.max() <= 0.0
    o = pairs[0].observations[:, 0]
    q = o[:, 2:] @ BALANCE_W[2:]
    expected = np.where(
        pairs[0].absorbing[:, 0], 0.0, (q - q.max(1, keepdims=True))[np.arange(120), pairs[0].actions[:, 0]]
    )
    np.testing.assert_allclose(adv[:, 0], expected, atol=1e-6)
    assert rollout_return("CartPole-v1", oracle, 2) > 150 > rollout_return("CartPole-v1", None, 2)


def test_oracle_folder_refusals(tmp_path: Path, cartpole: gym.Env[Any, Any]) -> None:
    with pytest.raises(ValueError, match=r"no oracle\.json"):
        load_advantage_oracle(tmp_path, cartpole)
    folder = write_balance_oracle(tmp_path / "o")
    write_npz(folder / "q_net.npz", w0=np.zeros((3, 2), np.float32), b0=np.zeros(2, np.float32))
    with pytest.raises(ValueError, match=r"layer 0 is \(3, 2\).*expected \(4, 2\)"):
        load_advantage_oracle(folder, cartpole)


def _fitted(
    kind: type, cartpole: gym.Env[Any, Any], oracle: Any, pairs: Any, members: int = 3
) -> NeuralEnsemble:
    learner = kind(cartpole.observation_space, cartpole.action_space, n_members=members, seed=1, n_epochs=20)
    model = NeuralEnsemble(learner)
    labels = RegretTeacher(oracle=oracle)(*pairs)
    from rlhf.rollouts import RolloutPreferences

    model.update(RolloutPreferences(*pairs, labels), np.random.default_rng(0), first_round=True)
    return model


def test_reward_learner_logits_are_beta_times_reward_sums(cartpole: Any, oracle: Any, pairs: Any) -> None:
    model = _fitted(NeuralRewardLearner, cartpole, oracle, pairs)
    assert isinstance(model, OnlineRewardModel) and isinstance(model, PairScorer)
    first, second = pairs
    logits = model.member_logits(first, second, "fitted")
    assert logits.shape == (3, 120)
    np.testing.assert_allclose(model.member_logits(first, second, "partial_return"), logits)
    # by hand: member m's Σ_t r̂_m(o_t, a_t) over non-absorbing transitions, first minus second
    members = model.learner.model.members  # type: ignore[union-attr]

    def sums(seg: RolloutSegments, m: int) -> np.ndarray:
        x = model.learner.encoder.tensor(seg.observations[:, :-1])
        with torch.no_grad():
            r = members[m].action_scores(x).numpy()
        taken = np.take_along_axis(r, seg.actions[..., None], axis=-1)[..., 0]
        return np.where(seg.absorbing, 0.0, taken).sum(axis=1)

    for m in range(3):
        np.testing.assert_allclose(logits[m], sums(first, m) - sums(second, m), rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="regret logits need a model of A\\*"):
        model.member_logits(first, second, "regret")
    assert 0 < mutual_information(logits).max() <= np.log(2)


def test_regret_learner_reads_both_models_and_one_member_has_no_information(
    cartpole: Any, oracle: Any, pairs: Any
) -> None:
    model = _fitted(NeuralRegretLearner, cartpole, oracle, pairs)
    first, second = pairs
    regret = model.member_logits(first, second, "regret")
    np.testing.assert_allclose(regret, model.member_logits(first, second, "fitted"))
    partial = model.member_logits(first, second, "partial_return")
    assert partial.shape == regret.shape and not np.allclose(partial, regret)
    single = _fitted(NeuralAdvantageLearner, cartpole, oracle, pairs, members=1)
    np.testing.assert_allclose(
        mutual_information(single.member_logits(first, second, "regret")), 0, atol=1e-12
    )


def test_updates_are_warm_started_and_fit_the_labels(cartpole: Any, oracle: Any, pairs: Any) -> None:
    from rlhf.rollouts import RolloutPreferences

    prefs = RolloutPreferences(*pairs, RegretTeacher(oracle=oracle)(*pairs))
    learner = NeuralAdvantageLearner(cartpole.observation_space, cartpole.action_space, n_members=2, seed=0)
    model = NeuralEnsemble(learner, first_round_epochs=100, epochs_per_round=5)
    model.update(prefs, np.random.default_rng(0), first_round=True)
    assert learner.n_epochs == 100
    before = model.member_logits(*pairs, "fitted")
    model.update(prefs, np.random.default_rng(0), first_round=False)
    after = model.member_logits(*pairs, "fitted")
    assert learner.n_epochs == 5 and model.n_updates == 2
    # five more epochs from the fitted weights move the logits a little, not back to an untrained model
    decided = prefs.labels != 0.5
    agree = lambda z: np.mean((z.mean(0) > 0)[decided] == (prefs.labels > 0.5)[decided])  # noqa: E731
    assert agree(before) > 0.8 and agree(after) > 0.8
    assert 0 < np.abs(after - before).max()


def test_greedy_agent_and_refusals(cartpole: Any) -> None:
    agent = GreedyNeuralAgent()
    assert isinstance(agent, ImprovableAgent)
    with pytest.raises(RuntimeError, match="improve"):
        agent.policy()
    with pytest.raises(TypeError, match="NeuralLearner"):
        NeuralEnsemble(object())  # type: ignore[arg-type]
    learner = NeuralRewardLearner(cartpole.observation_space, cartpole.action_space)
    with pytest.raises(ValueError, match="epochs_per_round"):
        NeuralEnsemble(learner, epochs_per_round=0)


def _loop(cartpole: Any, oracle: Any, run_dir: Path | None, agent: Any, teacher: Any = None) -> OnlineLoop:
    learner = NeuralRegretLearner(
        cartpole.observation_space, cartpole.action_space, n_members=2, seed=0, n_epochs=15
    )
    return OnlineLoop(
        gym.make("CartPole-v1"), teacher or RegretTeacher(oracle=oracle), NeuralEnsemble(learner), agent,
        make_selector("regret_aware"), n_rounds=3, initial_fraction=0.2, pairing="random", agent_steps=256,
        evaluate=lambda p: rollout_return("CartPole-v1", p, 1), run_dir=run_dir, seed=0,
    )  # fmt: skip


def test_sb3_agent_trains_on_the_learned_reward_every_round(cartpole: Any, oracle: Any) -> None:
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    agent = SB3RewardAgent(
        make_vec_env("CartPole-v1", n_envs=2, seed=0),
        lambda v: PPO("MlpPolicy", v, n_steps=32, batch_size=64, n_epochs=1, seed=0, device="cpu"),
    )
    learner = NeuralRewardLearner(cartpole.observation_space, cartpole.action_space, n_members=2, n_epochs=5)
    loop = OnlineLoop(
        gym.make("CartPole-v1"), RegretTeacher(oracle=oracle), NeuralEnsemble(learner), agent,
        make_selector("disagreement"), n_rounds=2, initial_fraction=0.5, pairing="random", agent_steps=64,
    )  # fmt: skip
    loop.learn(8)
    assert agent.algorithm.num_timesteps == 2 * 64 and agent.steps_trained == 2 * 64
    obs = np.random.default_rng(0).normal(size=(3, 4)).astype(np.float32)
    reward = agent.venv.reward_fn(obs, np.array([0, 1, 0]), obs, np.zeros(3, bool))
    np.testing.assert_allclose(reward, learner.action_values(obs)[[0, 1, 2], [0, 1, 0]])
    assert all(r.agent_seconds > 0 and r.update_seconds > 0 for r in loop.history)


class Counting:
    def __init__(self, inner: Any, fail_on_call: int | None = None) -> None:
        self.inner, self.fail_on_call, self.calls, self.pairs = inner, fail_on_call, 0, 0

    def __call__(self, first: Any, second: Any, rng: Any = None) -> np.ndarray:
        self.calls += 1
        if self.calls == self.fail_on_call:
            raise KeyboardInterrupt("killed")
        self.pairs += len(first)
        return np.asarray(self.inner(first, second, rng))


def test_killed_neural_loop_resumes_without_asking_again(cartpole: Any, oracle: Any, tmp_path: Path) -> None:
    reference = _loop(cartpole, oracle, tmp_path / "ref", GreedyNeuralAgent())
    reference.learn(30)
    killed = Counting(RegretTeacher(oracle=oracle), fail_on_call=3)
    with pytest.raises(KeyboardInterrupt):
        _loop(cartpole, oracle, tmp_path / "run", GreedyNeuralAgent(), killed).learn(30)
    teacher = Counting(RegretTeacher(oracle=oracle))
    resumed = _loop(cartpole, oracle, tmp_path / "run", GreedyNeuralAgent(), teacher)
    resumed.learn(30)
    plan = query_schedule(30, 3, initial_fraction=0.2)
    assert killed.pairs == sum(plan[:2]) and teacher.pairs == plan[2] and teacher.calls == 1
    assert resumed.curve == reference.curve
    assert [r.replayed for r in resumed.history] == [True, True, False]


def test_uniform_selector_needs_no_scorer(pairs: Any) -> None:
    idx = UniformSelector().select(*pairs, 7, np.random.default_rng(0))
    assert len(set(idx.tolist())) == 7
