"""The policy solver: sparse structure built once per MDP, the same solutions as a dense solve."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st

from rlhf import policy_solver as ps
from rlhf.planning import NonTerminatingPolicyError, policy_evaluation, solve_policy_systems
from rlhf.policy_solver import PolicySolver, policy_solver


def _random_mdp(
    rng: np.random.Generator, s: int, a: int, deterministic: bool
) -> tuple[np.ndarray, np.ndarray]:
    if deterministic:
        p = np.zeros((s, a, s))
        p[np.arange(s)[:, None], np.arange(a)[None], rng.integers(0, s, (s, a))] = 1.0
    else:
        p = rng.random((s, a, s)) * (rng.random((s, a, s)) < 0.3)
        p[:, :, 0] += 1e-3
        p /= p.sum(axis=2, keepdims=True)
    term = np.zeros(s, dtype=bool)
    term[rng.choice(s, size=max(1, s // 10), replace=False)] = True
    return p, term


def _dense_reference(p, pi, b, term, gamma):
    """``(I − γ P_π) x = b`` by numpy on the non-terminal states, one policy at a time."""
    keep = ~term
    out = np.zeros(b.shape)
    for i in range(pi.shape[0]):
        p_pi = np.einsum("sa,sat->st", pi[i], p)[keep][:, keep]
        a = np.eye(int(keep.sum())) - gamma * p_pi
        out[i, keep] = np.linalg.solve(a, b[i, keep].reshape(int(keep.sum()), -1)).reshape(b[i, keep].shape)
    return out


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    s=st.integers(2, 30),
    a=st.integers(1, 4),
    deterministic=st.booleans(),
    one_hot=st.booleans(),
    gamma=st.sampled_from([0.0, 0.5, 0.9, 0.999]),
    dense=st.booleans(),
)
def test_solver_equals_a_dense_solve(seed, s, a, deterministic, one_hot, gamma, dense):
    rng = np.random.default_rng(seed)
    p, term = _random_mdp(rng, s, a, deterministic)
    n_pol = 3
    if one_hot:
        pi = np.zeros((n_pol, s, a))
        pi[np.arange(n_pol)[:, None], np.arange(s)[None], rng.integers(0, a, (n_pol, s))] = 1.0
    else:
        pi = rng.random((n_pol, s, a)) + 0.1
        pi /= pi.sum(axis=2, keepdims=True)
    b = rng.normal(size=(n_pol, s, 2))
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(ps, "DENSE_SOLVE_STATES", s if dense else 0)
        for transition in (p, sp.csr_matrix(p.reshape(s * a, s))):
            x = PolicySolver(transition, term, gamma).solve(pi, b)
            np.testing.assert_allclose(x, _dense_reference(p, pi, b, term, gamma), rtol=1e-9, atol=1e-9)
            assert np.all(x[:, term] == 0.0)


def test_functional_solve_is_used_on_deterministic_mdps_and_matches_lu(monkeypatch):
    rng = np.random.default_rng(3)
    p, term = _random_mdp(rng, 40, 4, deterministic=True)
    monkeypatch.setattr(ps, "DENSE_SOLVE_STATES", 0)
    solver = PolicySolver(sp.csr_matrix(p.reshape(160, 40)), term, 0.999)
    assert solver.successor is not None
    acts = rng.integers(0, 4, 40)
    r = rng.normal(size=(40, 4))
    v = solver.evaluate_actions(acts, r)
    pi = np.zeros((1, 40, 4))
    pi[0, np.arange(40), acts] = 1.0
    lu = _dense_reference(p, pi, (pi[0] * r).sum(1)[None], term, 0.999)[0]
    np.testing.assert_allclose(v, lu, rtol=1e-10, atol=1e-9)
    assert len(solver._factors) == 0  # no factorisation was needed


def test_factorisations_are_reused_for_the_same_policy(monkeypatch):
    rng = np.random.default_rng(4)
    p, term = _random_mdp(rng, 30, 3, deterministic=False)
    monkeypatch.setattr(ps, "DENSE_SOLVE_STATES", 0)
    solver = PolicySolver(p, term, 0.9)
    pi = np.full((1, 30, 3), 1.0 / 3.0)
    first = solver.factor(pi[0])
    assert solver.factor(pi[0].copy()) is first
    x1 = solver.solve(pi, np.ones((1, 30)))
    x2 = solver.solve(pi, np.ones((1, 30)))
    np.testing.assert_array_equal(x1, x2)
    assert len(solver._factors) == 1


def test_the_cache_builds_once_and_sees_in_place_changes():
    rng = np.random.default_rng(5)
    p, term = _random_mdp(rng, 12, 2, deterministic=False)
    csr = sp.csr_matrix(p.reshape(24, 12))
    s1 = policy_solver(csr, term, 0.9)
    assert policy_solver(csr, term, 0.9) is s1
    assert policy_solver(csr, term, 0.5) is not s1
    csr.data[:] = csr.data[::-1].copy()  # rows no longer the same distribution: a different matrix
    assert policy_solver(csr, term, 0.9) is not s1


def test_memory_grows_with_transitions_not_states_squared(monkeypatch):
    """A 2,500-state chain with 20 policies: the solver keeps O(transitions) arrays only."""
    s = 2500
    nxt = np.minimum(np.arange(s) + 1, s - 1)
    p = sp.csr_matrix((np.ones(s), (np.arange(s), nxt)), shape=(s, s))
    term = np.zeros(s, dtype=bool)
    term[-1] = True
    solver = PolicySolver(p, term, 0.999)
    sizes = [v.nbytes for v in vars(solver).values() if isinstance(v, np.ndarray)]
    assert max(sizes) <= 8 * 4 * s
    x = solver.solve(np.ones((20, s, 1)), np.ones((20, s)))
    expected = (1 - 0.999 ** (s - 1 - np.arange(s))) / (1 - 0.999)
    np.testing.assert_allclose(x[0], expected, rtol=1e-10)


def test_singular_systems_raise_the_planning_error(monkeypatch):
    p = np.zeros((3, 1, 3))
    p[0, 0, 1] = p[1, 0, 0] = p[2, 0, 2] = 1.0  # 0 ↔ 1 forever; 2 terminal
    term = np.array([False, False, True])
    for limit in (0, 10):
        monkeypatch.setattr(ps, "DENSE_SOLVE_STATES", limit)
        with pytest.raises(NonTerminatingPolicyError):
            solve_policy_systems(p, np.ones((1, 3, 1)), np.ones((1, 3)), term, 1.0)


def test_policy_evaluation_unchanged_on_a_loop_with_a_terminal():
    p = np.zeros((3, 2, 3))
    p[0, 0, 1] = p[1, 0, 0] = 1.0
    p[0, 1, 2] = p[1, 1, 2] = p[2, :, 2] = 1.0
    r = np.array([[1.0, 0.0], [1.0, 5.0], [0.0, 0.0]])
    term = np.array([False, False, True])
    v = policy_evaluation(p, r, np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0]]), term, 0.5)
    np.testing.assert_allclose(v, [1 + 0.5 * 5, 5, 0])
