"""`python train.py neural`: a --quick run end to end, and bad input as one line with exit code 2."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from rlhf_commands.cli import main

METHODS = {"greedy_advantage", "ppo_partial_return", "ppo_regret", "ppo_true_reward", "random"}


def _check_results(out: Path, env: str, teacher: str, exact: bool) -> dict:  # type: ignore[type-arg]
    results = json.loads((out / "results.json").read_text())
    assert set(results) == {"env", "teacher", "n_pairs", "methods"}
    assert results["env"] == env and results["teacher"] == teacher and 0 < results["n_pairs"] <= 200
    assert set(results["methods"]) == METHODS
    for m in results["methods"].values():
        assert set(m) == {"true_return", "true_return_std", "scaled_return"}
        assert isinstance(m["true_return"], float) and m["true_return_std"] == 0.0
        assert (m["scaled_return"] is not None) == exact
    assert (out / "curves.png").stat().st_size > 1000
    tb = list((out / "tb").rglob("events.out.tfevents*"))
    assert len(tb) == 3  # one TensorBoard log per PPO method
    details = json.loads((out / "details.json").read_text())
    curve = details["per_seed"][0]["curves"]["ppo_true_reward"]
    assert curve[0][0] == 0 and len(curve) >= 2  # true-return evaluations from step 0 on
    assert json.loads((out / "config.json").read_text())["command"] == "neural"
    return results


def test_quick_delivery_run_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    assert (
        main(["neural", "--env", "delivery_env/Delivery-v0", "--out", str(out), "--quick", "--seed", "3"])
        == 0
    )
    results = _check_results(out, "delivery_env/Delivery-v0", "regret", exact=True)
    assert results["methods"]["random"]["scaled_return"] == 0.0
    assert all(m["scaled_return"] <= 1.0 + 1e-9 for m in results["methods"].values())
    details = json.loads((out / "details.json").read_text())
    assert (
        details["oracle"]["kind"] == "tabular"
        and details["config"]["env_kwargs"]["observation"] == "coordinates"
    )
    assert "greedy_advantage" in capsys.readouterr().out
    # the fitted learners are saved: the loaded Â*'s greedy policy scores what the run reported
    import gymnasium as gym

    from rlhf.learners.neural import NeuralLearner, NeuralRegretLearner
    from rlhf.rollouts import projected_scaled_return

    saved = details["per_seed"][0]["learners"]
    assert saved["advantage"]["saved"] == "models/seed3/advantage"
    advantage = NeuralLearner.load(out / saved["advantage"]["saved"])
    assert advantage.epochs_done_ == saved["advantage"]["epochs"]
    env = gym.make("delivery_env/Delivery-v0", observation="coordinates")
    scaled = projected_scaled_return(advantage.greedy_policy(), env, gamma=0.999)
    assert scaled == pytest.approx(results["methods"]["greedy_advantage"]["scaled_return"], abs=1e-12)
    regret = NeuralRegretLearner.load(out / saved["regret"]["saved"])
    assert regret.gamma == 0.999 and regret.epochs_done_ == saved["regret"]["epochs"]


@pytest.mark.slow
def test_quick_cartpole_run_with_a_partial_return_teacher(tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert (
        main(["neural", "--env", "CartPole-v1", "--out", str(out), "--quick", "--teacher", "partial_return"])
        == 0
    )
    _check_results(out, "CartPole-v1", "partial_return", exact=False)


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--env", "Pendulum-v1"], "--env Pendulum-v1: expected a Discrete action space"),
        (["--env", "Blackjack-v1"], "--env Blackjack-v1: observation space Tuple"),
        (["--env", "CartPole-v1", "--oracle", "tabular"], "--oracle tabular: CartPole-v1 has no tabular MDP"),
        (["--env", "CartPole-v1", "--oracle", "cached"], "--oracle cached: no trained oracle in"),
        (["--env", "NoSuchEnv-v0"], "--env NoSuchEnv-v0:"),
        (["--env", "CartPole-v1", "--env-kwargs", "[1]"], "--env-kwargs: expected a JSON object"),
        (["--env", "CartPole-v1", "--n-pairs", "0"], "--n-pairs: expected >= 1"),
        (
            ["--env", "delivery_env/Delivery-v0", "--segment-policy", "oracle"],
            "--segment-policy oracle: needs a DQN oracle",
        ),
        (
            ["--env", "CartPole-v1", "--segment-policy", "oracle", "--segment-epsilon", "1.5"],
            "--segment-epsilon: expected 0 <= epsilon <= 1",
        ),
    ],
)
def test_bad_input_is_one_line_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], flags: list[str], message: str
) -> None:
    out = tmp_path / "run"
    assert main(["neural", *flags, "--out", str(out), "--quick"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and message in err and "\n" not in err
    assert not out.exists()  # nothing written


def test_another_commands_folder_is_refused_before_any_work(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    out.mkdir()
    (out / "config.json").write_text('{"command": "sweep"}')
    assert main(["neural", "--env", "Pendulum-v1", "--out", str(out), "--quick"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: --out {out}: is the run folder of `train.py sweep`") and "\n" not in err
    assert sorted(p.name for p in out.iterdir()) == ["config.json"]


def test_a_stopped_run_resumes_from_its_phases(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    argv = ["neural", "--env", "delivery_env/Delivery-v0", "--out", str(out), "--quick", "--seed", "1"]
    assert main(argv) == 0
    fresh = (out / "results.json").read_bytes()
    phases = out / "phases"
    assert sorted(p.stem for p in phases.glob("*.json")) == sorted(
        ["seed1_learners", *(f"seed1_{m}" for m in METHODS)]
    )
    # A run stopped before its last PPO method and random: those phases are missing.
    for name in ("seed1_ppo_true_reward", "seed1_random"):
        (phases / f"{name}.json").unlink()
    (out / "results.json").unlink()
    # A stored phase is read back, not recomputed: a changed value shows up in the results.
    meta = json.loads((phases / "seed1_greedy_advantage.json").read_text())
    meta["values"]["true_return"] = 12345.0
    (phases / "seed1_greedy_advantage.json").write_text(json.dumps(meta))
    capsys.readouterr()
    assert main(argv) == 0
    assert "resuming: 4 of 6 phases already done" in capsys.readouterr().out
    resumed = json.loads((out / "results.json").read_text())
    assert resumed["methods"]["greedy_advantage"]["true_return"] == 12345.0
    meta["values"]["true_return"] = json.loads(fresh)["methods"]["greedy_advantage"]["true_return"]
    (phases / "seed1_greedy_advantage.json").write_text(json.dumps(meta))
    (phases / "seed1_ppo_regret.json").unlink()  # needs the learners again: loaded from models/
    capsys.readouterr()
    assert main(argv) == 0
    assert "seed 1: learners loaded from" in capsys.readouterr().out
    assert (out / "results.json").read_bytes() == fresh
    shutil.rmtree(out / "models")  # without the saved learners they are fitted again: the same bytes
    (phases / "seed1_ppo_regret.json").unlink()
    assert main(argv) == 0
    assert "learners loaded" not in capsys.readouterr().out
    assert (out / "results.json").read_bytes() == fresh
