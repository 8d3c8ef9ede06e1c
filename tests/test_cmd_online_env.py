"""``train.py online --quick --env CartPole-v1`` end to end: neural ensembles, PPO trained each round on
the learned reward, the regret teacher with an oracle folder; results.json schema, curves, resume."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import train
from rlhf.io import write_json, write_npz
from rlhf.loop import query_schedule


def write_balance_oracle(folder: Path) -> Path:
    """A hand-made linear CartPole Q-network: Q(o, right) − Q(o, left) = 2 (θ + 0.5 θ̇) (it balances)."""
    folder.mkdir(parents=True, exist_ok=True)
    w = np.array([[0.0, 0.0], [0.0, 0.0], [-1.0, 1.0], [-0.5, 0.5]], dtype=np.float32)
    write_npz(folder / "q_net.npz", w0=w, b0=np.zeros(2, np.float32))
    meta = {"format": "peers.q_mlp", "format_version": 1, "obs_dim": 4, "n_actions": 2, "hidden": [],
            "activation": "relu", "env_id": "CartPole-v1"}  # fmt: skip
    write_json(folder / "oracle.json", meta)
    return folder


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[int, Path, list[str]]:
    root = tmp_path_factory.mktemp("online_env")
    argv = [
        "online",
        "--quick",
        "--env",
        "CartPole-v1",
        "--oracle",
        str(write_balance_oracle(root / "oracle")),
    ]
    return train.main([*argv, "--out", str(root / "run")]), root / "run", argv


def test_quick_cartpole_writes_the_schema(quick_run: tuple[int, Path, list[str]]) -> None:
    code, out, _ = quick_run
    assert code == 0
    for name in ("results.json", "config.json", "curves.json", "curves.png"):
        assert (out / name).stat().st_size > 0, name
    results = json.loads((out / "results.json").read_text())
    assert results["env"] == "CartPole-v1" and results["queries"] == 24
    assert list(results["methods"]) == [
        "uniform_partial_return",
        "regret_aware_regret",
        "greedy_advantage_uniform",
    ]
    assert results["oracle_return"] > results["threshold_90"] > results["random_return"] > 0
    used = np.cumsum(query_schedule(24, 3, initial_fraction=0.1)).tolist()
    for row in results["methods"].values():
        assert {"true_return", "true_return_std", "curve", "wall_seconds", "queries_to_90"} <= set(row)
        assert [q for q, _ in row["curve"]] == used
        assert row["true_return"] == row["curve"][-1][1] and 0 < row["true_return"] <= 500
        assert len(row["queries_to_90"]) == 1
    loop = out / "loops" / "regret_aware_regret" / "seed_0"
    assert len(list((loop / "labels").glob("round_*.npz"))) == 3
    assert list((loop / "logs").glob("events.out.tfevents.*")), "TensorBoard events"
    header = (loop / "logs" / "progress.csv").read_text().splitlines()[0]
    assert "eval/true_return" in header and "time/agent_seconds" in header


def test_rerun_reuses_the_loops_and_refuses_other_flags(
    quick_run: tuple[int, Path, list[str]], capsys
) -> None:
    _, out, argv = quick_run
    before = (out / "results.json").read_bytes()
    assert train.main([*argv, "--out", str(out)]) == 0
    assert (out / "results.json").read_bytes() == before
    assert train.main([*argv, "--queries", "30", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "other settings" in err[0]
