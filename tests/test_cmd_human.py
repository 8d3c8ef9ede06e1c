"""``train.py human --quick`` in-process on the published human data: results.json, Figs. 6 and 12."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import train
from rlhf_commands.human import partition_indices

HUMAN = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "human"
CONDITIONS = ["Privileged-Control", "Regret-Privileged"]


def test_partitions_are_disjoint_equal_and_seeded():
    parts = partition_indices(1793, 5, 1793 // 5, seed=3)
    assert [len(p) for p in parts] == [358] * 5
    flat = np.concatenate(parts)
    assert len(np.unique(flat)) == 5 * 358 and flat.max() < 1793
    again = partition_indices(1793, 5, 358, seed=3)
    assert all(np.array_equal(a, b) for a, b in zip(parts, again))
    assert not np.array_equal(partition_indices(1793, 5, 358, seed=4)[0], parts[0])
    with pytest.raises(ValueError, match="cannot cut"):
        partition_indices(10, 3, 4, seed=0)


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    if not HUMAN.is_dir():
        pytest.skip(f"human data not found at {HUMAN}")
    out = tmp_path_factory.mktemp("human") / "run"
    args = [
        "human",
        "--quick",
        "--data",
        str(HUMAN),
        "--conditions",
        *CONDITIONS,
        "--backend",
        "serial",
        "--no-progress",
        "--out",
        str(out),
    ]
    return train.main(args), out


def test_quick_human_writes_results_and_figures(quick_run):
    code, out = quick_run
    assert code == 0
    res = json.loads((out / "results.json").read_text())
    assert res["conditions"] == CONDITIONS and res["partitions"] == [1, 2]
    sizes = res["config"]["resolved"]["condition_sizes"]
    assert sizes == {"Privileged-Control": 1793, "Regret-Privileged": 2531}
    assert len(res["groups"]) == 2 * 2 * 2
    for g in res["groups"]:
        # REFERENCE A4: partitions of ⌊min_n / k⌋ pairs, min_n = 1793 (the NO-STATS condition).
        assert g["partition_size"] == 1793 // g["partitions"]
        assert g["n"] == g["partitions"]  # one seed in --quick
        assert 0.0 <= g["fraction_near_optimal"] <= 1.0
    assert len(res["wilcoxon"]) == 4
    records = [json.loads(p.read_text()) for p in (out / "cells").glob("*.json")]
    assert len(records) == 2 * (1 + 2) * 2
    assert all(r["result"]["n_pairs"] == r["cell"]["size"] for r in records)
    for name in ("fig6.png", "fig12.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    assert "Wilcoxon" in (out / "summary.txt").read_text()


def test_regret_learns_near_optimal_reward_from_all_no_stats_pairs(quick_run):
    """Outcome check: with all 1793 NO-STATS pairs the regret model's r̂ is near-optimal (thesis Fig. 6;
    the reference gets 0.9987 on this very partition, REFERENCE B3)."""
    _, out = quick_run
    res = json.loads((out / "results.json").read_text())
    g = next(
        g
        for g in res["groups"]
        if (g["condition"], g["partitions"], g["model"]) == ("Privileged-Control", 1, "regret")
    )
    assert g["min"] > 0.9


def test_unknown_condition_is_a_user_error(tmp_path, capsys):
    if not HUMAN.is_dir():
        pytest.skip(f"human data not found at {HUMAN}")
    code = train.main(["human", "--data", str(HUMAN), "--conditions", "Nope", "--out", str(tmp_path)])
    assert code == 2 and "error: --conditions" in capsys.readouterr().err
