"""True-reward evaluation callback (Q-learning and SB3), AAC, and SB3 on learned rewards."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from stable_baselines3 import DQN
from stable_baselines3.common.logger import configure

from rlhf.callbacks import (
    PolicyEvaluationCallback,
    TrueRewardCallback,
    area_above_curve,
    current_policy_table,
    folderless_logger,
)
from rlhf.evaluation import PolicyEvaluator
from rlhf.policies import GreedyAdvantagePolicy
from rlhf.qlearning import QLearning
from rlhf.sb3_agents import make_learned_reward_vec_env, train_sb3
from rlhf.wrappers import LinearFeatureReward, RewardTable


@pytest.fixture(scope="module")
def mdp(mdps):
    return mdps.grid_mdp()


@pytest.fixture(scope="module")
def make_env(mdps, mdp):
    return lambda: mdps.TabularEnv(mdp, max_episode_steps=100)


@pytest.fixture(scope="module")
def evaluator(mdp):
    return PolicyEvaluator.from_mdp(mdp)


class TestAreaAboveCurve:
    def test_known_answers(self) -> None:
        assert area_above_curve([1.0] * 5) == 0.0
        assert area_above_curve([0.0] * 5) == 1.0
        assert area_above_curve([-7.0, -3.0, -1.5]) == 2.0  # clipped at -1
        assert area_above_curve([-7.0, -3.0], clip=None) == pytest.approx(1 + 5.0)
        assert area_above_curve([0.25]) == 0.75

    def test_relation_to_the_reference(self) -> None:
        """The reference's 80 − trapz(curve, dx=1) over 81 points is 80 × AAC."""
        curve = np.clip(np.linspace(-2.0, 1.2, 81), -1, 1)
        reference = 80 - np.sum(0.5 * (curve[1:] + curve[:-1]))
        assert 80 * area_above_curve(curve) == pytest.approx(reference)
        assert area_above_curve(np.linspace(0, 1, 81)) == pytest.approx(0.5)

    def test_uneven_steps_and_budget_invariance(self) -> None:
        # A curve at 0 until x = 1, then 1: area 1 · 1 + trapezoid... over x in [0, 4].
        assert area_above_curve([0.0, 0.0, 1.0, 1.0], [0, 1, 2, 4]) == pytest.approx((1 + 0.5) / 4)
        # The same curve sampled twice as densely has the same AAC.
        x = np.linspace(0, 1000, 11)
        x2 = np.linspace(0, 1000, 21)
        assert area_above_curve(x / 1000, x) == pytest.approx(area_above_curve(x2 / 1000, x2))

    @pytest.mark.parametrize(
        "curve, steps, clip",
        [
            ([], None, (-1, 1)),
            ([np.nan], None, (-1, 1)),
            ([0, 1], [1, 1], (-1, 1)),
            ([0, 1], [0], (-1, 1)),
            ([0, 1], None, (1, -1)),
        ],
    )
    def test_errors(self, curve, steps, clip) -> None:
        with pytest.raises(ValueError):
            area_above_curve(curve, steps, clip)


def test_callback_records_a_curve_for_q_learning(make_env, evaluator, tmp_path: Path) -> None:
    model = QLearning(make_env(), seed=0)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    callback = PolicyEvaluationCallback(evaluator, eval_freq=1000)
    model.learn(10_000, callback=callback)
    steps, scaled = callback.curve
    np.testing.assert_array_equal(steps, np.arange(0, 10_001, 1000))
    # Q = 0 at the start: the max-entropy greedy policy is uniform random, scaled return 0.
    assert scaled[0] == pytest.approx(0.0, abs=1e-12)
    assert scaled[-1] == pytest.approx(evaluator.scaled_return(model.greedy_policy()))
    assert callback.policy_table().shape == (20, 4)
    assert scaled[-1] >= 0.9
    np.testing.assert_allclose(
        callback.average_returns,
        evaluator.random_return + scaled * (evaluator.optimal_return - evaluator.random_return),
    )
    assert callback.aac() == pytest.approx(area_above_curve(scaled, steps))
    csv = (tmp_path / "progress.csv").read_text()
    assert "eval/scaled_return" in csv.splitlines()[0] and "eval/mean_reward" in csv.splitlines()[0]


def test_continued_training_extends_the_curve(make_env, evaluator) -> None:
    model = QLearning(make_env(), seed=0)
    callback = PolicyEvaluationCallback(evaluator, eval_freq=500)
    model.learn(1000, callback=callback)
    model.learn(1000, callback=callback, reset_num_timesteps=False)
    np.testing.assert_array_equal(callback.timesteps, np.arange(0, 2001, 500))
    assert np.isfinite(callback.aac())


def test_current_policy_table_of_each_model_kind(make_env, evaluator) -> None:
    adv = evaluator.optimal.advantages
    table = current_policy_table(GreedyAdvantagePolicy(adv), 20, 4)
    np.testing.assert_allclose(table, evaluator.optimal_policy)
    q = QLearning(make_env(), seed=0)
    q.q_table[:] = adv
    np.testing.assert_allclose(current_policy_table(q, 20, 4), evaluator.optimal_policy)


def test_sb3_dqn_on_learned_reward_runs_and_logs(mdp, make_env, evaluator, tmp_path: Path) -> None:
    """SB3 DQN on the wrapped env (one-hot obs by SB3): a PolicyEvaluationCallback passed in scores it,
    TensorBoard gets events, and the true-reward rollout mean is logged beside SB3's."""
    callback = PolicyEvaluationCallback(evaluator, eval_freq=200)
    model = train_sb3(
        "dqn",
        make_env,
        600,
        reward=LinearFeatureReward(np.asarray(mdp.reward_weights) * 0.5),
        callbacks=[callback],
        seed=0,
        tensorboard_log=tmp_path / "tb",
        learning_starts=100,
    )
    steps, scaled = callback.curve
    np.testing.assert_array_equal(steps, [0, 200, 400, 600])
    assert np.all(np.isfinite(scaled))
    table = current_policy_table(model, 20, 4)
    assert table.shape == (20, 4) and np.all(table.sum(axis=1) == 1)
    # The deterministic greedy table is what predict returns, and the score is that table's.
    actions, _ = model.predict(np.arange(20), deterministic=True)
    np.testing.assert_array_equal(np.argmax(table, axis=1), actions)
    assert scaled[-1] == pytest.approx(evaluator.scaled_return(table))
    events = list((tmp_path / "tb").rglob("events.out.tfevents.*"))
    assert events and events[0].parent.name == "DQN_1"
    # The true-reward curve and rollout mean reach TensorBoard, next to SB3's own keys.
    logged = b"".join(e.read_bytes() for e in events)
    for tag in (b"eval/scaled_return", b"eval/mean_reward", b"train/loss", b"rollout/ep_true_rew_mean"):
        assert tag in logged, tag
    assert isinstance(model, DQN)


def test_true_reward_callback_is_the_true_episode_return(mdp, make_env, tmp_path: Path) -> None:
    """rollout/ep_true_rew_mean is the mean env return of finished episodes; with twice the true
    weights SB3's rollout/ep_rew_mean is twice it."""
    true_cb = TrueRewardCallback()
    logger = configure(str(tmp_path), ["csv"])
    train_sb3(
        "ppo",
        make_env,
        1024,
        reward=LinearFeatureReward(2 * mdp.reward_weights),
        callbacks=[true_cb],
        logger=logger,
        seed=0,
        n_envs=2,
        n_steps=256,
        batch_size=128,
        n_epochs=1,
    )
    logger.close()
    assert len(true_cb.episode_returns) > 0
    lines = (tmp_path / "progress.csv").read_text().splitlines()
    header = lines[0].split(",")
    last = dict(zip(header, lines[-1].split(",")))
    assert float(last["rollout/ep_rew_mean"]) == pytest.approx(
        2 * float(last["rollout/ep_true_rew_mean"]), rel=1e-5
    )


def test_learned_reward_vec_env_reports_both_rewards(mdp, make_env) -> None:
    table = np.random.default_rng(0).normal(size=(20, 4))
    venv = make_learned_reward_vec_env(make_env, RewardTable(table), n_envs=2, seed=0)
    obs = venv.reset()
    actions = np.array([0, 3])
    _, rewards, _, infos = venv.step(actions)
    np.testing.assert_allclose(rewards, table[obs, actions], rtol=1e-6)
    np.testing.assert_allclose([i["original_reward"] for i in infos], mdp.reward_matrix[obs, actions])
    with pytest.raises(ValueError, match="table"):
        make_learned_reward_vec_env(make_env, RewardTable(table[:3]))


def test_callback_rejects_bad_frequency(evaluator) -> None:
    with pytest.raises(ValueError, match="eval_freq"):
        PolicyEvaluationCallback(evaluator, eval_freq=0)
    with pytest.raises(ValueError, match="tie_tol"):  # a negative tolerance selects no action (NaN policy)
        PolicyEvaluationCallback(evaluator, eval_freq=10, tie_tol=-1e-6)


def test_sb3_ppo_budget_and_unknown_algorithm(make_env, evaluator) -> None:
    callback = PolicyEvaluationCallback(evaluator, eval_freq=512)
    model = train_sb3(
        "ppo", make_env, 256, callbacks=[callback], seed=0, n_envs=2, n_steps=64, batch_size=64, n_epochs=1
    )
    assert callback.timesteps[0] == 0 and callback.timesteps[-1] == model.num_timesteps
    with pytest.raises(ValueError, match="algorithm"):
        train_sb3("a2c", make_env, 10)  # type: ignore[arg-type]


def test_no_sb3_temp_folder_without_a_logger(
    make_env, evaluator, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """Q-learning and SB3 PPO/DQN run with no logger and no TensorBoard folder, silent and verbose:
    nothing appears in the temp dir (SB3's own default makes an empty SB3-<date> folder per run), and
    verbose still prints the logger's table."""
    import tempfile

    temp = tmp_path / "tmp"
    temp.mkdir()
    monkeypatch.setenv("TMPDIR", str(temp))
    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    monkeypatch.setattr(tempfile, "tempdir", None)
    assert Path(tempfile.gettempdir()) == temp
    for verbose in (0, 1):
        QLearning(make_env(), seed=0, verbose=verbose, log_interval=2).learn(
            300, callback=PolicyEvaluationCallback(evaluator, eval_freq=100)
        )
        QLearning(make_env(), seed=0, verbose=verbose).logger.record("x", 1.0)
        train_sb3(
            "ppo", make_env, 128, seed=0, verbose=verbose, n_envs=2, n_steps=64, batch_size=64, n_epochs=1
        )
        train_sb3("dqn", make_env, 200, seed=0, verbose=verbose, learning_starts=50)
    printed = capsys.readouterr().out
    assert "exploration_rate" in printed and "n_updates" in printed  # Q-learning's and SB3's tables
    assert not list(temp.glob("SB3-*")), list(temp.iterdir())
    assert folderless_logger().dir is None and folderless_logger(1).output_formats
