"""``train.py advantage-vs-reward --quick`` in-process (§7.3), and properties of the three uses of Â*."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import train
from delivery_env import compile_board, delivery_task
from delivery_env.generator import generate_random_board
from rlhf.evaluation import PolicyEvaluator
from rlhf.experiments.advantage import advantage_policies, max_advantage, same_greedy_actions, score_advantage
from rlhf.planning import value_iteration
from rlhf.wrappers import shift_advantage

QUICK = ["advantage-vs-reward", "--quick", "--backend", "serial", "--no-progress"]


def test_quick_advantage_vs_reward(tmp_path):
    out = tmp_path / "run"
    assert train.main([*QUICK, "--out", str(out)]) == 0
    for name in ("results.json", "config.json", "summary.txt", "advantage_vs_reward.png"):
        assert (out / name).stat().st_size > 0, name
    results = json.loads((out / "results.json").read_text())
    assert [(g["labels"], g["size"]) for g in results["groups"]] == [("noiseless", 300), ("noiseless", 1000)]
    for g in results["groups"]:
        for use in ("greedy_advantage", "advantage_as_reward", "shifted_advantage_as_reward"):
            assert g[use]["n"] == 3
            assert 0.0 <= g[use]["fraction_near_optimal"] <= 1.0
    # Corollary 7.1 on every learned Â*: the shifted table used as a reward behaves exactly as greedy Â*.
    assert results["shifted_equals_greedy"] == {"n_cells": 6, "n_mismatch": 0, "max_abs_difference": 0.0}
    assert len(results["per_mdp"]) == 6


_BOARD = generate_random_board(3, shape=(3, 4))
_MDP = _BOARD.compile()
# Dense arrays: value iteration on random tables with loops needs ~10^4 sweeps, cheap when dense.
_EV = PolicyEvaluator(_MDP.transition_matrix, _MDP.reward_matrix, _MDP.terminal_mask, _MDP.initial_state_dist)


@settings(max_examples=8, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.1, 20.0))
def test_shifted_table_has_max_zero_and_the_greedy_policy(seed, scale):
    """For any table: shifted max is 0 everywhere, the greedy action sets are unchanged, and value
    iteration on the shifted table yields exactly the greedy-table policy."""
    rng = np.random.default_rng(seed)
    table = scale * rng.standard_normal((_MDP.n_states, _MDP.n_actions))
    table[_MDP.terminal_mask] = 0.0
    shifted = shift_advantage(table)
    assert np.allclose(max_advantage(shifted), 0.0)
    assert same_greedy_actions(table, shifted)
    pols = advantage_policies(_EV, table)
    np.testing.assert_allclose(pols.shifted_advantage_as_reward, pols.greedy_advantage, atol=1e-12)


def test_constant_offset_breaks_advantage_as_reward_but_not_greedy():
    """Â* = A* + c with c > 0 (max far from 0): greedy Â* stays optimal, Â* as reward prefers never
    terminating (c/(1−γ) beats the goal) and is far from optimal; the shift repairs it (§7.3)."""
    mdp = compile_board(delivery_task())
    ev = PolicyEvaluator.from_mdp(mdp)
    adv = np.asarray(
        value_iteration(mdp.transition_sparse, mdp.reward_matrix, mdp.terminal_mask, 0.999).advantages
    )
    offset = adv + 1.0
    offset[mdp.terminal_mask] = 0.0
    scores = score_advantage(ev, offset)
    assert scores["greedy_advantage"] == pytest.approx(1.0, abs=1e-6)
    assert scores["shifted_advantage_as_reward"] == pytest.approx(1.0, abs=1e-6)
    assert scores["advantage_as_reward"] < 0.5


def test_bad_labels_are_refused(tmp_path, capsys):
    assert train.main(["advantage-vs-reward", "--gamma", "1.5", "--out", str(tmp_path / "o")]) == 2
    assert "--gamma" in capsys.readouterr().err
