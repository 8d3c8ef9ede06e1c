"""``train.py absorbing --quick`` in-process (Figs. 8–9), and the Â* helpers it relies on."""

from __future__ import annotations

import json

import numpy as np
import pytest

import train
from delivery_env import compile_board, delivery_task
from rlhf.evaluation import PolicyEvaluator
from rlhf.experiments.advantage import max_advantage, score_advantage
from rlhf.planning import value_iteration

QUICK = ["absorbing", "--quick", "--backend", "serial", "--no-progress"]

# quick_run (tests/conftest.py): train.main([*QUICK, "--out", <tmp>/run]) once for this module.


def test_quick_absorbing_writes_results_plots_and_summary(quick_run):
    code, out = quick_run
    assert code == 0
    for name in (
        "results.json",
        "config.json",
        "summary.txt",
        "fig8_max_advantage.png",
        "fig9_performance.png",
    ):
        assert (out / name).stat().st_size > 0, name
    results = json.loads((out / "results.json").read_text())
    assert results["n_mdps"] == 3
    (group,) = results["groups"]
    assert (group["labels"], group["size"]) == ("noiseless", 1000)
    for arm in ("with_absorbing", "without_absorbing"):
        assert group[arm]["greedy_advantage"]["n"] == 3
        assert group[arm]["max_advantage"]["n_states"] > 0
    for key in ("greedy_advantage", "advantage_as_reward", "max_advantage_mean_abs"):
        assert 0.0 <= group["wilcoxon_with_vs_without"][key]["pvalue"] <= 1.0
    assert "pooled over sizes" in (out / "summary.txt").read_text()


def test_quick_absorbing_arms_differ_only_in_absorbing_segments(quick_run):
    """The 'without' datasets contain no pair with an absorbing-state transition, the 'with' ones do;
    the shifted Â* used as a reward always scores exactly like greedy Â* (Corollary 7.1)."""
    _, out = quick_run
    records = [json.loads(p.read_text()) for p in sorted((out / "cells").glob("*.json"))]
    assert len(records) == 6
    for rec in records:
        res, cell = rec["result"], rec["cell"]
        if cell["include_absorbing"]:
            assert res["fraction_pairs_with_absorbing"] > 0.0
        else:
            assert res["fraction_pairs_with_absorbing"] == 0.0
        assert res["shifted_advantage_as_reward"] == pytest.approx(res["greedy_advantage"], abs=1e-9)
        assert 0 < len(res["max_advantage"]) < res["n_states"]  # start states only (terminals excluded)
        assert res["max_advantage_mean_abs"] == pytest.approx(np.abs(res["max_advantage"]).mean(), abs=1e-5)


def test_rerun_recomputes_nothing(quick_run, capsys):
    _, out = quick_run
    before = {p.name: p.stat().st_mtime_ns for p in (out / "cells").glob("*.json")}
    assert train.main([*QUICK, "--out", str(out)]) == 0
    after = {p.name: p.stat().st_mtime_ns for p in (out / "cells").glob("*.json")}
    assert before == after


def test_true_optimal_advantage_has_max_zero_and_all_three_uses_are_optimal():
    """Known answer on the delivery task: A* has max_a = 0 in every state, and greedy A*, A* as
    reward and shifted A* as reward all reach scaled return 1 (Theorem 7.1 / Corollary 7.1)."""
    mdp = compile_board(delivery_task())
    ev = PolicyEvaluator.from_mdp(mdp)
    adv = np.asarray(
        value_iteration(mdp.transition_sparse, mdp.reward_matrix, mdp.terminal_mask, 0.999).advantages
    )
    assert np.abs(max_advantage(adv, mdp.initial_state_dist > 0)).max() < 1e-9
    scores = score_advantage(ev, adv)
    assert scores == pytest.approx(
        {"greedy_advantage": 1.0, "advantage_as_reward": 1.0, "shifted_advantage_as_reward": 1.0}, abs=1e-6
    )


def test_bad_flags_are_one_line_errors(tmp_path, capsys):
    assert train.main(["absorbing", "--sizes", "0", "--out", str(tmp_path / "o")]) == 2
    assert "--sizes" in capsys.readouterr().err
    assert train.main(["absorbing", "--mdps", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")]) == 2
