"""``train.py online --quick`` end to end on the delivery task: results.json schema, curves, resume,
one-line errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import train
from rlhf.experiments.online import parse_method, queries_to_reach
from rlhf.loop import query_schedule

QUICK = ["online", "--quick"]

# quick_run (tests/conftest.py): train.main([*QUICK, "--out", <tmp>/run]) once for this module.


def test_quick_online_writes_the_schema(quick_run) -> None:
    code, out = quick_run
    assert code == 0
    for name in ("results.json", "config.json", "curves.json", "curves.png"):
        assert (out / name).stat().st_size > 0, name
    results = json.loads((out / "results.json").read_text())
    assert set(results) == {"env", "queries", "methods"}
    assert results["env"] == "delivery_env/Delivery-v0" and results["queries"] == 24
    assert list(results["methods"]) == [
        "uniform_partial_return",
        "regret_aware_regret",
        "greedy_advantage_uniform",
    ]
    used = np.cumsum(query_schedule(24, 3)).tolist()
    for row in results["methods"].values():
        assert set(row) == {"true_return", "true_return_std", "curve"}
        assert [q for q, _ in row["curve"]] == used
        assert row["true_return"] == row["curve"][-1][1] and row["true_return_std"] == 0.0
        assert all(v <= 1.0 + 1e-9 for _, v in row["curve"])  # a scaled return
    loop = out / "loops" / "regret_aware_regret" / "seed_0"
    assert len(list((loop / "labels").glob("round_*.npz"))) == 3
    assert list((loop / "logs").glob("events.out.tfevents.*")), "TensorBoard events"
    assert "eval/true_return" in (loop / "logs" / "progress.csv").read_text().splitlines()[0]


def test_rerun_reuses_every_loop_and_refuses_other_flags(quick_run, capsys) -> None:
    _, out = quick_run
    before = (out / "results.json").read_bytes()
    assert train.main([*QUICK, "--out", str(out)]) == 0
    assert (out / "results.json").read_bytes() == before
    assert train.main([*QUICK, "--queries", "30", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and "other settings" in err[0]


@pytest.mark.parametrize(
    ("flags", "needle"),
    [
        (["--methods", "volume_regret"], "--methods: 'volume_regret' is not"),
        (["--queries", "0"], "--queries: expected an integer >= 1"),
        (["--seeds", "0"], "--seeds: expected at least one seed"),
        (["--env", "Pendulum-v1"], "expected a Discrete action space"),
        (
            ["--env", "CartPole-v1", "--methods", "regret_aware_partial_return"],
            "regret-aware selection needs",
        ),
        (["--env", "CartPole-v1", "--oracle", "/nonexistent/oracle"], "no oracle.json"),
        (["--env", "NoSuchEnv-v0"], "--env:"),
    ],
)
def test_bad_input_is_one_line_exit_2(tmp_path: Path, capsys, flags: list[str], needle: str) -> None:
    assert train.main([*QUICK, *flags, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "o" / "results.json").exists()


def test_method_names_and_threshold() -> None:
    assert parse_method("regret_aware_regret") == ("regret_aware", "regret")
    assert parse_method("disagreement_partial_return") == ("disagreement", "partial_return")
    assert parse_method("greedy_advantage_uniform") == ("uniform", "greedy_advantage")
    assert queries_to_reach([[10, 0.2], [20, 0.95], [30, 0.8]]) == 20
    assert queries_to_reach([[10, 0.2]]) is None
