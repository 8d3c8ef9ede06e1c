"""``--protocol authors`` on ``absorbing``, ``advantage-vs-reward`` and ``shaping`` (quick, in-process)."""

from __future__ import annotations

import json

import train
from rlhf.experiments.protocol_cells import with_protocol
from rlhf.experiments.runner import cell_key


def _run(tmp_path, command, protocol="authors"):
    out = tmp_path / command
    code = train.main(
        [
            command,
            "--quick",
            "--protocol",
            protocol,
            "--backend",
            "serial",
            "--no-progress",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    return json.loads((out / "results.json").read_text()), json.loads((out / "config.json").read_text())


def test_absorbing_authors_reports_the_per_state_statistic(tmp_path):
    results, config = _run(tmp_path, "absorbing")
    assert config["protocol"] == "authors" and config["resolved"]["protocol"] == "authors"
    (group,) = results["groups"]
    test = group["wilcoxon_with_vs_without"]["max_abs_per_state_all_states"]
    assert test["n_states"] > 3 and 0.0 <= test["pvalue"] <= 1.0
    # The authors' without arm never sees a terminal state, so it has no absorbing pairs either.
    assert group["without_absorbing"]["fraction_pairs_with_absorbing"] == 0.0


def test_shaping_authors_counts_episodes_and_q_learns_a_star(tmp_path):
    results, _ = _run(tmp_path, "shaping")
    assert set(results["rewards"]) == {"true_reward", "optimal_advantage", "learned_advantage"}
    cells = sorted((tmp_path / "shaping" / "cells").glob("*.json"))
    rec = json.loads(cells[0].read_text())
    assert rec["cell"]["protocol"] == "authors" and rec["cell"]["qlearning"]["budget_unit"] == "episodes"
    assert rec["result"]["timesteps"][:3] == [0.0, 20.0, 40.0] and rec["result"]["timesteps"][-1] == 1600.0


def test_advantage_vs_reward_authors_runs(tmp_path):
    results, _ = _run(tmp_path, "advantage-vs-reward")
    assert results["n_mdps"] == 3


def test_project_protocol_keeps_cell_keys():
    cell = {
        "experiment": "advantage",
        "mdp": {"name": "x"},
        "learner": {"learning_rate": 0.05},
        "gamma": 0.999,
    }
    assert cell_key(with_protocol(cell, "project")) == cell_key(cell)
    authors = with_protocol(cell, "authors")
    assert authors["protocol"] == "authors" and authors["learner"]["learning_rate"] == 2.0


def test_absorbing_authors_released_runs_and_records_its_learner(tmp_path):
    results, config = _run(tmp_path, "absorbing", "authors-released")
    assert config["resolved"]["protocol"] == "authors-released"
    (group,) = results["groups"]
    assert group["without_absorbing"]["fraction_pairs_with_absorbing"] == 0.0
    rec = json.loads(sorted((tmp_path / "absorbing" / "cells").glob("*.json"))[0].read_text())
    assert rec["cell"]["protocol"] == "authors-released"
    assert rec["cell"]["learner"]["train_terminal_entering"] is False
