"""`python train.py` (the main job) with a tiny budget: every artefact, determinism, flag errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import train
from rlhf.callbacks import area_above_curve
from rlhf_commands.main_job import Args, run

TINY = {
    "n_pairs": 300,
    "advantage_steps": 60,
    "reward_steps": 30,
    "rl_steps": 1500,
    "sb3_steps": 512,
    "eval_freq": 500,
    "progress": False,
}

Q_METHODS = (
    "q_learning_true_reward",
    "q_learning_regret_reward",
    "q_learning_advantage_as_reward",
    "q_learning_shifted_advantage",
    "q_learning_true_advantage",
)
ZERO_SAMPLE = (
    "greedy_advantage",
    "value_iteration_regret_reward",
    "value_iteration_partial_return_reward",
    "value_iteration_advantage_as_reward",
    "value_iteration_shifted_advantage",
)


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("main")
    assert run(Args(**TINY, out=root / "a")) == 0
    assert run(Args(**TINY, out=root / "b")) == 0
    return root / "a", root / "b"


def test_writes_every_artefact(runs: tuple[Path, Path]) -> None:
    out, _ = runs
    for name in (
        "config.json",
        "results.json",
        "timing.json",
        "curves.png",
        "heatmaps.png",
        "tables.npz",
        "dataset.npz",
    ):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    for png in ("curves.png", "heatmaps.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    config = json.loads((out / "config.json").read_text())
    assert config["n_pairs"] == 300 and config["seed"] == 0
    results = json.loads((out / "results.json").read_text())
    methods = results["methods"]
    assert set(methods) == {*ZERO_SAMPLE, *Q_METHODS, "ppo_regret_reward"}
    for key in ZERO_SAMPLE:
        assert methods[key]["aac"] is None and methods[key]["env_steps"] == 0
        assert np.isfinite(methods[key]["scaled_return"])
    for key in (*Q_METHODS, "ppo_regret_reward"):
        m = methods[key]
        assert 0.0 <= m["aac"] <= 2.0
        assert m["curve"]["steps"][0] == 0 and m["curve"]["scaled_return"][-1] == m["scaled_return"]
        # The reported AAC is the area above the stored curve (x = env steps).
        assert m["aac"] == pytest.approx(area_above_curve(m["curve"]["scaled_return"], m["curve"]["steps"]))
        assert m["best_scaled_return"] == max(m["curve"]["scaled_return"])
    assert methods["q_learning_true_reward"]["env_steps"] == 1500
    assert methods["q_learning_true_reward"]["curve"]["steps"] == [0, 500, 1000, 1500]
    # Corollary 7.1: with the true A* as reward (max_a A* = 0), Q-learning is near-optimal within
    # the tiny budget — a property of the RL path alone, whatever the learners give.
    assert methods["q_learning_true_advantage"]["scaled_return"] > 0.9
    # Shifting keeps the greedy policy: value iteration on the shifted Â* equals greedy Â*.
    assert methods["value_iteration_shifted_advantage"]["scaled_return"] == pytest.approx(
        methods["greedy_advantage"]["scaled_return"]
    )
    tables = np.load(out / "tables.npz", allow_pickle=False)
    assert tables["advantage"].shape == (100, 4) and tables["regret_weights"].shape == (6,)
    np.testing.assert_allclose(tables["shifted_advantage"].max(axis=1), 0.0, atol=1e-12)
    assert "q_table_q_learning_true_reward" in tables
    for method in (*Q_METHODS, "ppo_regret_reward", "learn_advantage", "learn_regret_reward"):
        assert list((out / "tensorboard" / method).glob("events.out.tfevents.*")), method


def test_same_seed_same_results(runs: tuple[Path, Path]) -> None:
    a, b = runs
    assert (a / "results.json").read_text() == (b / "results.json").read_text()


def test_bad_flags_give_one_error_line_and_exit_2(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    for flags in (["--n-pairs", "-5"], ["--beta", "0"], ["--rl-steps", "-1"], ["--eval-freq", "0"]):
        assert train.main([*flags, "--out", str(tmp_path / "bad")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: --"), err
    assert not (tmp_path / "bad").exists()
    (tmp_path / "file").write_text("x")
    assert train.main(["--out", str(tmp_path / "file"), "--rl-steps", "0"]) == 2
    assert capsys.readouterr().err.strip() == (
        f"error: --out {tmp_path / 'file'}: exists and is not a directory; choose a folder for the run"
    )


def test_a_failed_run_leaves_no_stale_results(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import rlhf_commands.main_job as main_job

    out = tmp_path / "run"
    out.mkdir()
    (out / "config.json").write_text('{"command": "main"}')  # an earlier main job's folder
    (out / "results.json").write_text('{"methods": {}}')
    (out / "timing.json").write_text("{}")

    def broken(*args: object, **kwargs: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(main_job, "make_synthetic_dataset", broken)
    with pytest.raises(OSError, match="disk full"):
        run(Args(**TINY, out=out))
    assert (out / "config.json").is_file()  # this run's flags
    assert not (out / "results.json").exists() and not (out / "timing.json").exists()


def test_ctrl_c_then_resume_gives_the_same_results(
    runs: tuple[Path, Path],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """Ctrl-C in the second Q-learning run: one line, exit 130, the 4 finished phases kept; the same
    command again reuses them, computes the rest and writes the uninterrupted run's results.json (and no
    SB3 temp folder appears on the way)."""
    import rlhf_commands.main_job as main_job

    real_learn = main_job.QLearning.learn
    calls = []

    def interrupted_learn(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_learn(self, *args, **kwargs)

    import tempfile

    temp = tmp_path / "tmp"
    temp.mkdir()
    monkeypatch.setenv("TMPDIR", str(temp))
    monkeypatch.setattr(tempfile, "tempdir", None)
    out = tmp_path / "run"
    flags = [f"--{k.replace('_', '-')}={v}" for k, v in TINY.items() if k != "progress"] + ["--no-progress"]
    monkeypatch.setattr(main_job.QLearning, "learn", interrupted_learn)
    assert train.main([*flags, "--out", str(out)]) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"interrupted: 4 of 9 phases done and kept in {out}; run the same command again to resume"]
    assert not (out / "results.json").exists()

    monkeypatch.setattr(main_job.QLearning, "learn", real_learn)
    assert train.main([*flags, "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "resuming: 4 of 9 phases already done in" in captured.err
    assert captured.out.count("(kept from an earlier run)") == 4
    assert (out / "results.json").read_text() == (runs[0] / "results.json").read_text()
    # Every logger was given explicitly: no empty SB3-<date> folder in the system temp dir.
    assert not list(temp.glob("SB3-*"))


def test_seeds_flag_errors(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    for flags, expected in (
        (["--seed", "1", "--seeds", "0", "1"], "error: --seed and --seeds: give one of them"),
        (
            ["--seeds", "3"],
            "error: --seeds: expected at least 2 distinct seeds, got [3] (use --seed for one)",
        ),
        (["--seeds", "0", "0"], "error: --seeds: expected at least 2 distinct seeds, got [0, 0]"),
        (["--seeds", "0", "-1"], "error: --seeds: expected an integer >= 0, got -1"),
        (["--seed", "-1"], "error: --seed: expected an integer >= 0, got -1"),
    ):
        assert train.main([*flags, "--out", str(tmp_path / "bad")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(expected), err
    assert not (tmp_path / "bad").exists()


def test_seeds_ctrl_c_resume_and_aggregate(
    runs: tuple[Path, Path],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """--seeds 0 1: each seed is a full single-seed run in seed<k>/ (seed 0's results equal a --seed 0
    run's); Ctrl-C in seed 1 keeps seed 0 and seed 1's finished phases, the same command resumes; the
    top-level results.json holds each method's mean, its 95% t-band and the per-seed values."""
    import rlhf_commands.main_job as main_job
    from rlhf.aggregate import seed_band

    real_learn = main_job.QLearning.learn
    calls = []

    def interrupted_learn(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        calls.append(1)
        if len(calls) == 5 + 2:  # seed 0's five runs, then seed 1's second
            raise KeyboardInterrupt
        return real_learn(self, *args, **kwargs)

    out = tmp_path / "seeds"
    flags = [f"--{k.replace('_', '-')}={v}" for k, v in TINY.items() if k != "progress"] + ["--no-progress"]
    flags += ["--seeds", "0", "1", "--out", str(out)]
    monkeypatch.setattr(main_job.QLearning, "learn", interrupted_learn)
    assert train.main(flags) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert (
        err[-1]
        == f"interrupted: 13 of 18 phases done and kept in {out}; run the same command again to resume"
    )
    assert not (out / "results.json").exists() and (out / "seed0" / "results.json").is_file()

    monkeypatch.setattr(main_job.QLearning, "learn", real_learn)
    assert train.main(flags) == 0
    captured = capsys.readouterr()
    assert "resuming: 9 of 9 phases already done in" in captured.err
    assert "resuming: 4 of 9 phases already done in" in captured.err
    assert "over seeds 0, 1: mean [95% t-interval]" in captured.out

    per_seed = [json.loads((out / f"seed{k}" / "results.json").read_text()) for k in (0, 1)]
    single = json.loads((runs[0] / "results.json").read_text())
    assert per_seed[0]["methods"] == single["methods"]  # seed 0 of --seeds is the --seed 0 run
    assert per_seed[0]["methods"] != per_seed[1]["methods"]
    results = json.loads((out / "results.json").read_text())
    assert results["seeds"] == [0, 1] and results["runs"] == {"0": "seed0", "1": "seed1"}
    assert "Student-t" in results["band"]
    assert set(results["methods"]) == set(single["methods"])
    for key, m in results["methods"].items():
        values = [r["methods"][key]["scaled_return"] for r in per_seed]
        band = seed_band(values)
        assert m["per_seed"]["scaled_return"] == values
        assert m["scaled_return"] == pytest.approx(band.mean)
        assert m["scaled_return_band"] == pytest.approx([band.low, band.high])
        assert m["env_steps"] == per_seed[0]["methods"][key]["env_steps"]
        if key in ZERO_SAMPLE:
            assert m["aac"] is None and m["aac_band"] is None and "curve" not in m
        else:
            assert m["aac"] == pytest.approx(np.mean([r["methods"][key]["aac"] for r in per_seed]))
            curve = m["curve"]
            assert curve["steps"] == per_seed[0]["methods"][key]["curve"]["steps"]
            clipped = np.clip([r["methods"][key]["curve"]["scaled_return"] for r in per_seed], -1, 1)
            np.testing.assert_allclose(curve["scaled_return"], clipped.mean(axis=0))
            assert np.all(np.array(curve["low"]) <= np.array(curve["scaled_return"]) + 1e-12)
            assert np.all(np.array(curve["high"]) >= np.array(curve["scaled_return"]) - 1e-12)
    assert (out / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    config = json.loads((out / "config.json").read_text())
    assert config["command"] == "main" and config["seeds"] == [0, 1] and config["seed"] is None


def test_tensorboard_and_csv_use_sb3_keys(runs: tuple[Path, Path]) -> None:
    """Evaluation logs as SB3's eval/mean_reward (beside eval/scaled_return), time as SB3's
    time/time_elapsed (CSV; SB3 keeps it out of TensorBoard too), and PPO on r̂ logs the true-reward
    rollout mean beside its learned-reward one."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out, _ = runs

    def scalars(method: str) -> set[str]:
        acc = EventAccumulator(str(out / "tensorboard" / method))
        acc.Reload()
        return set(acc.Tags()["scalars"])

    def csv_keys(method: str) -> set[str]:
        return set((out / "tensorboard" / method / "progress.csv").read_text().splitlines()[0].split(","))

    for method in ("q_learning_true_reward", "q_learning_regret_reward", "ppo_regret_reward"):
        tags = scalars(method)
        assert {"eval/mean_reward", "eval/scaled_return", "rollout/ep_rew_mean"} <= tags, (method, tags)
        assert "time/time_elapsed" in csv_keys(method)
        assert not {"eval/average_return", "time/elapsed_s"} & (tags | csv_keys(method))
    assert "rollout/ep_true_rew_mean" in scalars("ppo_regret_reward")
    assert "rollout/ep_true_rew_mean" in scalars("q_learning_regret_reward")  # learned reward: true one too
    ppo = EventAccumulator(str(out / "tensorboard" / "ppo_regret_reward"))
    ppo.Reload()
    true_means = [e.value for e in ppo.Scalars("rollout/ep_true_rew_mean")]
    assert true_means and all(np.isfinite(true_means))
