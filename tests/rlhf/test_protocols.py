"""The authors' and our protocols of the Â* experiments (rlhf.experiments.protocols, protocol_qlearning)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from rlhf.evaluation import PolicyEvaluator
from rlhf.experiments.protocol_qlearning import aac, greedy_table_policy, q_learning_curve
from rlhf.experiments.protocols import (
    AUTHORS,
    PROJECT,
    LearnerSettings,
    QLearningSettings,
    authors_initial_table,
    authors_without_pairs,
    learn_advantage,
    make_protocol_dataset,
    near_optimal,
    protocol_by_name,
    touches_terminal,
)
from rlhf.segments import Segments


def _segments(states: list[list[int]]) -> Segments:
    s = np.asarray(states, dtype=np.int64)
    return Segments(s, np.zeros((s.shape[0], s.shape[1] - 1), dtype=np.int64))


def test_touches_terminal_counts_entering_and_leaving():
    term = np.array([False, False, True])
    segs = _segments([[0, 1, 0, 1], [0, 1, 1, 2], [0, 2, 2, 2], [1, 0, 0, 0]])
    # Entering at the last step counts (the authors' rule), unlike our from-absorbing rule.
    assert touches_terminal(segs, term).tolist() == [False, True, True, False]
    assert segs.has_absorbing(term).tolist() == [False, False, True, False]


def _line_mdp():
    """0 <-> 1 <-> 2 -> 3 (terminal); action 0 left, 1 right; everything costs 1, entering 3 pays +5."""
    from types import SimpleNamespace

    n, a = 4, 2
    p = np.zeros((n, a, n))
    for s in range(3):
        p[s, 0, max(s - 1, 0)] = 1.0
        p[s, 1, s + 1] = 1.0
    p[3, :, 3] = 1.0
    phi = np.zeros((n, a, n, 2))
    phi[:3, :, :3, 0] = 1.0
    phi[2, 1, 3, 1] = 1.0
    phi *= (p > 0)[..., None]
    term = np.array([False, False, False, True])
    d0 = np.array([1.0, 1.0, 1.0, 0.0]) / 3
    w = np.array([-1.0, 5.0])
    ns = SimpleNamespace(
        transition_matrix=p, feature_matrix=phi, terminal_mask=term, initial_state_dist=d0, reward_weights=w
    )
    return ns


class _Arrays:
    def __init__(self, ns):
        self.transition_matrix = ns.transition_matrix
        self.feature_matrix = ns.feature_matrix
        self.terminal_mask = ns.terminal_mask
        self.initial_state_dist = ns.initial_state_dist
        self.reward_weights = ns.reward_weights


def test_authors_without_pairs_have_no_terminal_and_are_seeded():
    m = _line_mdp()
    term = m.terminal_mask
    a1 = authors_without_pairs(
        m.transition_matrix,
        500,
        np.random.default_rng(3),
        terminal_mask=term,
        start_dist=m.initial_state_dist,
    )
    a2 = authors_without_pairs(
        m.transition_matrix,
        500,
        np.random.default_rng(3),
        terminal_mask=term,
        start_dist=m.initial_state_dist,
    )
    for seg in a1:
        assert len(seg) == 500
        assert not touches_terminal(seg, term).any()
    assert np.array_equal(a1[0].states, a2[0].states) and np.array_equal(a1[1].actions, a2[1].actions)


def test_without_rules_differ_on_terminal_entering_transitions():
    m = _line_mdp()
    rng = np.random.default_rng(0)
    ours = make_protocol_dataset(m, 2000, rng, noise="noiseless", include_absorbing=False, protocol=PROJECT)
    theirs = make_protocol_dataset(
        m, 2000, np.random.default_rng(0), noise="noiseless", include_absorbing=False, protocol=AUTHORS
    )
    enter = lambda d: np.any(d.first.states[:, 1:] == 3) or np.any(d.second.states[:, 1:] == 3)  # noqa: E731
    # Ours keeps segments entering the terminal at their last step; the authors' drop every such pair.
    assert enter(ours)
    assert not enter(theirs)
    assert not ours.first.has_absorbing(m.terminal_mask).any()


def test_authors_labels_round_to_two_decimals():
    m = _line_mdp()
    d = make_protocol_dataset(
        m, 3000, np.random.default_rng(1), noise="noiseless", include_absorbing=True, protocol=AUTHORS
    )
    assert set(np.unique(d.labels)) <= {0.0, 0.5, 1.0}
    # At gamma 0.999 two segments whose regrets differ by (1 − γ)·V-sized amounts (< 0.005) tie after
    # rounding but not under the 1e-9 tolerance: rounding gives at least as many ties.
    ours = make_protocol_dataset(
        m, 3000, np.random.default_rng(1), noise="noiseless", include_absorbing=True, protocol=PROJECT
    )
    assert np.array_equal(d.first.states, ours.first.states)
    assert np.count_nonzero(d.labels == 0.5) >= np.count_nonzero(ours.labels == 0.5)


def test_authors_initial_table_bound_and_seed():
    t = authors_initial_table(10, 4, 0)
    assert t.shape == (10, 4)
    assert np.abs(t).max() <= 1 / np.sqrt(40)
    assert np.array_equal(t, authors_initial_table(10, 4, 0))
    assert not np.array_equal(t, authors_initial_table(10, 4, 1))


def test_learn_advantage_authors_settings_are_deterministic_and_fit(mdps):
    m = mdps.chain_mdp(2)
    d = make_protocol_dataset(
        m, 400, np.random.default_rng(0), noise="noiseless", include_absorbing=True, protocol=AUTHORS
    )
    fast = replace(AUTHORS.learner, n_steps=100)
    t1, i1 = learn_advantage(m, d, fast, seed=5)
    t2, _ = learn_advantage(m, d, fast, seed=99)  # init_seed = 0 fixed: the seed does not matter
    assert np.array_equal(t1, t2)
    assert np.all(t1[m.terminal_mask] == 0.0)
    assert i1["final_loss"] < np.log(2)


def test_learner_settings_validate():
    with pytest.raises(ValueError, match="learning_rate"):
        LearnerSettings(learning_rate=0.0, n_steps=1, select_best=True, init="zeros")
    with pytest.raises(ValueError, match="protocol"):
        protocol_by_name("nope")
    assert protocol_by_name("authors") is AUTHORS


def test_near_optimal_threshold_rules():
    x = np.array([0.9, 0.95, 0.5])
    assert near_optimal(x, AUTHORS).tolist() == [True, True, False]
    assert near_optimal(x, PROJECT).tolist() == [False, True, False]


def test_aac_known_answers():
    x = np.array([0.0, 1.0, 2.0])
    assert aac(x, np.ones(3)) == 0.0
    assert aac(x, np.zeros(3)) == 1.0
    assert aac(x, np.array([-5.0, -5.0, -5.0])) == 2.0
    assert aac(x, np.array([0.0, 1.0, 1.0])) == pytest.approx(0.25)


def test_greedy_table_policy_exact_vs_tolerant_ties():
    q = np.array([[0.0, 0.0, -1.0], [1e-9, 0.0, 0.0]])
    exact = greedy_table_policy(q, 0.0)
    assert exact[0].tolist() == [0.5, 0.5, 0.0] and exact[1].tolist() == [1.0, 0.0, 0.0]
    assert greedy_table_policy(q, 1e-6)[1].tolist() == pytest.approx([1 / 3] * 3)


def _qsetup():
    m = _line_mdp()
    ev = PolicyEvaluator.from_mdp(_Arrays(m))
    return m, ev


def test_first_index_tie_break_with_no_exploration_walks_left_forever():
    # Q = 0 everywhere and a reward of 0 for every action: first-index argmax always takes action 0
    # (left), so no episode ever reaches the terminal, and the evaluated greedy policy (exact ties:
    # uniform) never changes.
    m, ev = _qsetup()
    st = QLearningSettings(eps0=0.0, tie_break="first", budget=4, eval_every=2, max_episode_steps=10)
    c = q_learning_curve(
        m.transition_matrix,
        np.zeros((4, 2)),
        m.terminal_mask,
        np.array([0, 1, 2]),
        st,
        ev.scaled_return,
        seed=0,
    )
    assert c.x.tolist() == [0.0, 2.0, 4.0]
    assert c.n_episodes == 5 and c.n_steps == 50
    assert np.all(c.q_table == 0.0)
    assert np.allclose(c.scaled_returns, 0.0)  # uniform over exact ties = the uniform random policy


def test_random_tie_break_reaches_the_goal_and_learns():
    m, ev = _qsetup()
    r = ev.reward_matrix
    st = QLearningSettings(eps0=0.0, tie_break="random", budget=60, eval_every=20, max_episode_steps=50)
    c = q_learning_curve(
        m.transition_matrix, r, m.terminal_mask, np.array([0, 1, 2]), st, ev.scaled_return, seed=1
    )
    assert c.scaled_returns[-1] == pytest.approx(1.0)
    c2 = q_learning_curve(
        m.transition_matrix, r, m.terminal_mask, np.array([0, 1, 2]), st, ev.scaled_return, seed=1
    )
    assert np.array_equal(c.scaled_returns, c2.scaled_returns) and c.n_steps == c2.n_steps


def test_step_budget_evaluates_every_k_steps():
    m, ev = _qsetup()
    st = QLearningSettings(
        budget_unit="steps", budget=100, eval_every=25, tie_break="random", eval_tie_tol=1e-6
    )
    c = q_learning_curve(
        m.transition_matrix,
        ev.reward_matrix,
        m.terminal_mask,
        np.array([0, 1, 2]),
        st,
        ev.scaled_return,
        seed=0,
    )
    assert c.x.tolist() == [0.0, 25.0, 50.0, 75.0, 100.0]
    assert c.n_steps == 100


def test_exact_advantage_with_first_index_plateaus():
    # With A* as the reward the optimal actions pay exactly 0 and tie with untried actions (Q = 0):
    # the first-index argmax keeps taking an untried 0 action when it comes first.
    m, ev = _qsetup()
    adv = ev.optimal.advantages
    st = QLearningSettings(eps0=0.0, tie_break="first", budget=20, eval_every=20, max_episode_steps=30)
    c = q_learning_curve(
        m.transition_matrix, adv, m.terminal_mask, np.array([0, 1, 2]), st, ev.scaled_return, seed=0
    )
    # Left (action 0) is worse than right in every state, so after one update it is negative and the
    # agent moves right: it reaches the goal and ends optimal.
    assert c.scaled_returns[-1] == pytest.approx(1.0)
    assert np.all(c.q_table[:3, 0] <= 0.0)


def test_protocol_cells_run_on_a_grid(mdps):
    from rlhf.experiments.protocol_cells import (
        per_state_max_test,
        run_protocol_advantage_cell,
        run_protocol_shaping_cell,
    )

    m = mdps.grid_mdp()
    ev = PolicyEvaluator.from_mdp(m)
    base = {"mdp": {"name": "grid"}, "size": 300, "labels": "noiseless", "seed": 0, "gamma": 0.999}
    res = {
        inc: run_protocol_advantage_cell(m, ev, {**base, "protocol": "authors", "include_absorbing": inc})
        for inc in (True, False)
    }
    for r in res.values():
        assert len(r["max_advantage_all_states"]) == m.n_states
        assert {"greedy_advantage", "advantage_as_reward", "shifted_advantage_as_reward"} <= set(r)
    assert res[False]["fraction_pairs_with_absorbing"] == 0.0
    t = per_state_max_test([res[True]], [res[False]])
    assert t["n_states"] == m.n_states and 0.0 <= t["pvalue"] <= 1.0
    cell = {**base, "protocol": "authors", "reward": "optimal_advantage", "run": 0, "advantage": None}
    s1 = run_protocol_shaping_cell(m, ev, cell)
    assert len(s1["timesteps"]) == 81 and s1["x_unit"] == "episodes"
    assert s1 == {**run_protocol_shaping_cell(m, ev, cell), "q_seconds": s1["q_seconds"]}


def test_protocol_cell_uses_the_cells_learner_settings(mdps):
    """A cell's own learner (e.g. --n-steps under --protocol authors) is the one fitted, not the
    protocol's default (the cell key carries it, so the result must follow it)."""
    from dataclasses import asdict

    from rlhf.experiments.protocol_cells import protocol_advantage_table

    m = mdps.grid_mdp()
    kw = dict(name="grid", size=300, labels="noiseless", include_absorbing=True, seed=0, gamma=0.999)
    default, _ = protocol_advantage_table(m, AUTHORS, **kw)
    same, _ = protocol_advantage_table(m, AUTHORS, **kw, learner=AUTHORS.learner)
    short = replace(AUTHORS.learner, n_steps=3)
    few, _ = protocol_advantage_table(m, AUTHORS, **kw, learner=LearnerSettings(**asdict(short)))
    np.testing.assert_array_equal(default, same)
    assert np.abs(few - default).max() > 0.1
