"""Batched planning: ``warm_policy_iterations`` and ``PolicySolver.evaluate_many`` give each reward table
and policy exactly (bit for bit) what the one-at-a-time functions give, and the batched
``generate_policy_set`` is the one-draw-at-a-time loop: the same Π and the same rng state after it."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st

from rlhf import policy_solver as ps
from rlhf import successor_features as sf
from rlhf.planning import max_entropy_optimal_policy, warm_policy_iteration, warm_policy_iterations
from rlhf.policy_solver import PolicySolver
from rlhf.successor_features import REFERENCE_WEIGHT_VALUES, generate_policy_set


def _mdp(rng: np.random.Generator, s: int, a: int, deterministic: bool) -> tuple[np.ndarray, np.ndarray]:
    if deterministic:
        p = np.zeros((s, a, s))
        p[np.arange(s)[:, None], np.arange(a)[None], rng.integers(0, s, (s, a))] = 1.0
    else:
        p = rng.random((s, a, s)) * (rng.random((s, a, s)) < 0.3)
        p[:, :, 0] += 1e-3
        p /= p.sum(axis=2, keepdims=True)
    term = np.zeros(s, dtype=bool)
    term[rng.choice(s, size=max(1, s // 8), replace=False)] = True
    p[term] = 0.0
    p[term, :, np.flatnonzero(term)[:, None]] = 1.0  # absorbing
    return p, term


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    s=st.integers(2, 40),
    a=st.integers(1, 4),
    deterministic=st.booleans(),
    dense=st.booleans(),
    sparse=st.booleans(),
)
def test_batched_policy_iteration_is_one_at_a_time_bit_for_bit(seed, s, a, deterministic, dense, sparse):
    rng = np.random.default_rng(seed)
    p, term = _mdp(rng, s, a, deterministic)
    transition = sp.csr_matrix(p.reshape(s * a, s)) if sparse else p
    r = rng.choice([-2.0, -1.0, 0.0, 1.0, 5.0], size=(6, s, a)) + 0.1 * rng.normal(size=(6, s, a))
    start = rng.integers(0, a, (6, s))
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(ps, "DENSE_SOLVE_STATES", s if dense else 0)
        solver = PolicySolver(transition, term, 0.99)
        batched = warm_policy_iterations(solver, r, start, 1000)
        for i in range(6):
            one = warm_policy_iteration(
                transition, r[i], term, 0.99, start[i], 1000, PolicySolver(transition, term, 0.99)
            )
            assert one.converged and batched[i].converged
            np.testing.assert_array_equal(batched[i].q_values, one.q_values)
            np.testing.assert_array_equal(batched[i].actions, one.actions)
            assert batched[i].residual == one.residual


def test_a_round_cap_reports_unconverged_tables() -> None:
    rng = np.random.default_rng(0)
    p, term = _mdp(rng, 30, 3, deterministic=True)
    r = rng.normal(size=(4, 30, 3))
    start = np.zeros((4, 30), dtype=np.int64)
    one = [warm_policy_iteration(p, r[i], term, 0.99, start[i], 1) for i in range(4)]
    batched = warm_policy_iterations(PolicySolver(p, term, 0.99), r, start, 1)
    assert [b.converged for b in batched] == [o.converged for o in one]
    for b, o in zip(batched, one):
        np.testing.assert_array_equal(b.actions, o.actions)
        np.testing.assert_array_equal(b.q_values, o.q_values)


def test_evaluate_many_equals_evaluate_actions(monkeypatch) -> None:
    rng = np.random.default_rng(1)
    for deterministic in (True, False):
        p, term = _mdp(rng, 60, 4, deterministic)
        for limit in (0, 100):
            monkeypatch.setattr(ps, "DENSE_SOLVE_STATES", limit)
            solver = PolicySolver(sp.csr_matrix(p.reshape(240, 60)), term, 0.999)
            acts, r = rng.integers(0, 4, (5, 60)), rng.normal(size=(5, 60, 4))
            many = solver.evaluate_many(acts, r)
            for i in range(5):
                np.testing.assert_array_equal(many[i], solver.evaluate_actions(acts[i], r[i]))


def _one_at_a_time(p, phi, term, true_w, rng, n_policies, max_duplicates):
    """generate_policy_set's rule with one plan per draw (its definition, REFERENCE A4)."""
    values = np.asarray(REFERENCE_WEIGHT_VALUES)

    def plan(w):
        r = phi @ w
        res = warm_policy_iteration(p, r, term, 0.999, np.argmax(r, axis=1), 1000)
        return max_entropy_optimal_policy(res.q_values)

    seen = {plan(true_w).tobytes()}
    kept, dups = [], 0
    while len(kept) < n_policies and dups < max_duplicates:
        pi = plan(rng.choice(values, size=phi.shape[2]))
        if pi.tobytes() in seen:
            dups += 1
        else:
            seen.add(pi.tobytes())
            kept.append(pi)
    return np.stack(kept)


@pytest.mark.parametrize(
    "n_policies, max_duplicates, batch", [(100, 100, 32), (3, 100, 32), (100, 5, 4), (7, 7, 1)]
)
def test_policy_set_and_rng_state_equal_the_one_at_a_time_loop(
    mdps, monkeypatch, n_policies, max_duplicates, batch
):
    monkeypatch.setattr(sf, "_PLAN_BATCH", batch)
    mdp = mdps.grid_mdp()
    p, phi, term, w = mdp.transition_matrix, mdp.expected_features, mdp.terminal_mask, mdp.reward_weights
    rng_a, rng_b = np.random.default_rng(11), np.random.default_rng(11)
    pset = generate_policy_set(p, phi, term, w, rng_a, n_policies=n_policies, max_duplicates=max_duplicates)
    ref = _one_at_a_time(p, phi, term, w, rng_b, n_policies, max_duplicates)
    np.testing.assert_array_equal(pset.policies, ref)
    assert rng_a.random() == rng_b.random()  # the caller's generator is left where the loop leaves it
