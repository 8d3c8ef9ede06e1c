"""Exact tabular planning on tiny hand-made MDPs (plain numpy arrays; no delivery_env)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st

from rlhf.evaluation import PolicyEvaluator
from rlhf.planning import (
    NonTerminatingPolicyError,
    advantages,
    argmax_policy,
    expected_return,
    greedy_policy,
    max_entropy_optimal_policy,
    optimal_q_values,
    policy_evaluation,
    q_values,
    scaled_return,
    solve_policy_systems,
    uniform_random_policy,
    value_iteration,
    warm_policy_iteration,
)

RIGHT, STAY = 0, 1


def chain() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """States 0-1-2-3 in a line, 3 terminal. Action 0 moves right, action 1 stays.
    Every step costs -1 except entering the terminal from 2, which pays +10."""
    p = np.zeros((4, 2, 4))
    for s in range(3):
        p[s, RIGHT, s + 1] = 1.0
        p[s, STAY, s] = 1.0
    p[3, :, 3] = 1.0
    r = np.full((4, 2), -1.0)
    r[2, RIGHT] = 10.0
    r[3] = 0.0
    term = np.array([False, False, False, True])
    return p, r, term


def coin_flip() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One state; action 0 terminates with probability 1/2 (reward 1), action 1 stays (reward 0)."""
    p = np.zeros((2, 2, 2))
    p[0, 0] = [0.5, 0.5]
    p[0, 1, 0] = 1.0
    p[1, :, 1] = 1.0
    r = np.array([[1.0, 0.0], [0.0, 0.0]])
    return p, r, np.array([False, True])


# --------------------------------------------------------------------------- known answers


def test_value_iteration_chain_known_answers() -> None:
    p, r, term = chain()
    res = value_iteration(p, r, term, gamma=1.0)
    assert res.converged and res.gamma == 1.0
    np.testing.assert_array_equal(res.values, [8, 9, 10, 0])
    np.testing.assert_array_equal(res.q_values[:3], [[8, 7], [9, 8], [10, 9]])
    np.testing.assert_array_equal(res.advantages[:3], [[0, -1], [0, -1], [0, -1]])
    res = value_iteration(p, r, term, gamma=0.9)
    np.testing.assert_allclose(res.values, [-1 + 0.9 * 8, 8, 10, 0])
    assert not res.q_values.flags.writeable and not res.values.flags.writeable
    # Terminal rewards in the arrays are ignored: terminal states are absorbing with value 0.
    r2 = r.copy()
    r2[3] = 100.0
    np.testing.assert_array_equal(value_iteration(p, r2, term, gamma=1.0).values, [8, 9, 10, 0])


def test_value_iteration_stochastic_known_answer() -> None:
    p, r, term = coin_flip()
    for gamma in (1.0, 0.9, 0.0):
        res = value_iteration(p, r, term, gamma=gamma)
        # V = 1 + γ V / 2  →  V = 1 / (1 − γ/2)
        assert res.values[0] == pytest.approx(1.0 / (1.0 - gamma / 2))
        assert res.converged


def test_value_iteration_reports_non_convergence() -> None:
    p, r, term = chain()
    res = value_iteration(p, r, term, gamma=1.0, max_iter=2)
    assert not res.converged and res.n_iter == 2 and res.residual > 0
    res = value_iteration(p, r, term, gamma=0.99, max_iter=1, exact=False)
    assert not res.converged
    res = value_iteration(p, r, term, gamma=0.99, max_iter=1, exact=True)  # policy iteration finishes it
    assert res.converged
    np.testing.assert_allclose(res.values, [-1 + 0.99 * (-1 + 0.99 * 10), -1 + 0.99 * 10, 10, 0])


def test_policies() -> None:
    q = np.array([[1.0, 1.0, 0.0], [0.0, 2.0, 2.0 - 1e-9], [3.0, 2.0, 1.0]])
    np.testing.assert_allclose(max_entropy_optimal_policy(q), [[0.5, 0.5, 0], [0, 0.5, 0.5], [1, 0, 0]])
    np.testing.assert_allclose(max_entropy_optimal_policy(q, tol=0.0)[1], [0, 1, 0])
    # "greedy" means uniform over near-ties, the same as the max-entropy optimal policy; the one-hot
    # first-index argmax has its own name.
    np.testing.assert_array_equal(greedy_policy(q), max_entropy_optimal_policy(q))
    np.testing.assert_array_equal(greedy_policy(q, tol=0.0)[1], [0, 1, 0])
    np.testing.assert_array_equal(argmax_policy(q), [[1, 0, 0], [0, 1, 0], [1, 0, 0]])
    np.testing.assert_array_equal(uniform_random_policy(2, 4), np.full((2, 4), 0.25))
    np.testing.assert_array_equal(advantages(q).max(axis=1), 0.0)
    with pytest.raises(ValueError, match=r"q: expected shape \(S, A\)"):
        max_entropy_optimal_policy(np.zeros(3))
    # A negative tolerance or a NaN would leave a state with no action (a NaN policy row): refused.
    with pytest.raises(ValueError, match=r"tol: expected a finite tolerance >= 0, got -1\.0"):
        max_entropy_optimal_policy(q, tol=-1.0)
    with pytest.raises(ValueError, match=r"q: contains NaN \(first at state 2\)"):
        max_entropy_optimal_policy(np.where(np.arange(9).reshape(3, 3) == 7, np.nan, q))


def test_policy_evaluation_chain_known_answers() -> None:
    p, r, term = chain()
    uniform = uniform_random_policy(4, 2)
    # V2 = ½·10 + ½(−1 + V2) → 9; V1 = ½(−1 + V2) + ½(−1 + V1) → 7; V0 → 5.
    np.testing.assert_allclose(policy_evaluation(p, r, uniform, term, gamma=1.0), [5, 7, 9, 0])
    stay = np.tile([0.0, 1.0], (4, 1))
    np.testing.assert_allclose(policy_evaluation(p, r, stay, term, gamma=0.9)[:3], -1 / (1 - 0.9))
    with pytest.raises(NonTerminatingPolicyError, match=r"never terminates .* from state 0 at gamma = 1"):
        policy_evaluation(p, r, stay, term, gamma=1.0)
    assert issubclass(NonTerminatingPolicyError, ValueError)
    # Only state 2 loops: asking about states 0 and 1 only is still an error (they reach 2) ...
    mixed = np.tile([1.0, 0.0], (4, 1))
    mixed[2] = [0.0, 1.0]
    with pytest.raises(NonTerminatingPolicyError):
        policy_evaluation(p, r, mixed, term, gamma=1.0, states=np.array([True, False, False, False]))
    # ... while a policy that loops only where we don't ask returns nan there.
    p2 = p.copy()
    p2[0, RIGHT] = [1, 0, 0, 0]  # state 0 cannot leave
    v = policy_evaluation(
        p2, r, np.tile([1.0, 0.0], (4, 1)), term, gamma=1.0, states=np.array([False, True, True, False])
    )
    assert np.isnan(v[0]) and v[1] == 9 and v[2] == 10 and v[3] == 0


def test_expected_and_scaled_return_and_evaluator() -> None:
    p, r, term = chain()
    d0 = np.array([0.5, 0.5, 0.0, 0.0])
    assert expected_return(np.array([8.0, 9.0, 10.0, 0.0]), d0) == 8.5
    assert expected_return(np.array([8.0, 9.0, np.nan, 0.0]), d0) == 8.5  # states outside D0 ignored
    assert scaled_return(5.0, 10.0, 0.0) == 0.5
    assert scaled_return(-10.0, 10.0, 0.0) == -1.0
    with pytest.raises(ValueError, match=r"scaled return undefined: optimal return 1\.0 does not exceed"):
        scaled_return(0.0, 1.0, 1.0)
    ev = PolicyEvaluator(p, r, term, d0, gamma=1.0)
    assert ev.optimal_return == 8.5 and ev.random_return == 6.0
    assert ev.scaled_return(ev.optimal_policy) == 1.0
    assert ev.scaled_return(uniform_random_policy(4, 2)) == 0.0
    np.testing.assert_array_equal(ev.policy_for_reward(r)[:3], [[1, 0]] * 3)
    # A learned reward under which staying is best gives a policy that never terminates: a clear
    # error at γ = 1, not a number.
    lazy = np.zeros((4, 2))
    lazy[:, RIGHT] = -1.0
    np.testing.assert_array_equal(ev.policy_for_reward(lazy)[:3], [[0, 1]] * 3)
    with pytest.raises(NonTerminatingPolicyError):
        ev.scaled_return(ev.policy_for_reward(lazy))
    ev_d = PolicyEvaluator(p, r, term, d0)  # default γ = 0.999
    assert ev_d.gamma == 0.999
    sparse = PolicyEvaluator(sp.csr_matrix(p.reshape(8, 4)), r, term, d0)
    assert sparse.optimal_return == pytest.approx(ev_d.optimal_return, abs=1e-12)
    assert sparse.random_return == pytest.approx(ev_d.random_return, abs=1e-12)


def test_q_values_helper() -> None:
    p, r, term = chain()
    q = q_values(p, r, np.array([8.0, 9.0, 10.0, 0.0]), gamma=1.0, terminal_mask=term)
    np.testing.assert_array_equal(q, [[8, 7], [9, 8], [10, 9], [0, 0]])


# --------------------------------------------------------------------------- bad input


def test_bad_transition_matrices() -> None:
    p, r, term = chain()
    with pytest.raises(ValueError, match=r"transition_matrix: expected shape \(S, A, S\), got \(4, 8\)"):
        value_iteration(p.reshape(4, 8), r, term)
    with pytest.raises(ValueError, match=r"transition_matrix: expected shape \(S, A, S\), got \(4, 2, 3\)"):
        value_iteration(p[:, :, :3], r, term)
    bad = p.copy()
    bad[1, STAY, 1] = 0.9
    with pytest.raises(ValueError, match=r"probabilities of \(state 1, action 1\) sum to 0.9, expected 1"):
        value_iteration(bad, r, term)
    with pytest.raises(ValueError, match=r"probabilities of \(state 1, action 1\) sum to 0.9, expected 1"):
        policy_evaluation(sp.csr_matrix(bad.reshape(8, 4)), r, uniform_random_policy(4, 2), term)
    neg = p.copy()
    neg[0, RIGHT] = [-0.5, 1.5, 0, 0]
    with pytest.raises(ValueError, match="finite and non-negative"):
        value_iteration(neg, r, term)
    with pytest.raises(ValueError, match=r"sparse shape \(7, 4\) is not \(S\*A, S\)"):
        value_iteration(sp.csr_matrix(np.ones((7, 4)) / 4), r, term)


def test_bad_rewards_policies_and_arguments() -> None:
    p, r, term = chain()
    with pytest.raises(ValueError, match=r"reward_matrix: expected shape \(4, 2\), got \(2, 4\)"):
        value_iteration(p, r.T, term)
    with pytest.raises(ValueError, match="reward_matrix: contains NaN"):
        value_iteration(p, np.full((4, 2), np.nan), term)
    with pytest.raises(ValueError, match=r"terminal_mask: expected shape \(4,\), got \(3,\)"):
        value_iteration(p, r, term[:3])
    with pytest.raises(ValueError, match=r"gamma: expected a discount in \[0, 1\], got 1.5"):
        value_iteration(p, r, term, gamma=1.5)
    with pytest.raises(ValueError, match="max_iter: expected at least 1, got 0"):
        value_iteration(p, r, term, max_iter=0)
    with pytest.raises(
        ValueError, match=r"policy: expected shape \(4, 2\) of action probabilities, got \(4, 3\)"
    ):
        policy_evaluation(p, r, np.full((4, 3), 1 / 3), term)
    with pytest.raises(ValueError, match=r"policy: probabilities of state 0 sum to 0.5, expected 1"):
        policy_evaluation(p, r, np.full((4, 2), 0.25), term)
    with pytest.raises(
        ValueError, match="initial_state_dist: expected probabilities summing to 1, got sum 2"
    ):
        expected_return(np.zeros(4), np.ones(4) / 2)
    with pytest.raises(ValueError, match=r"initial_state_dist: expected shape \(4,\), got \(3,\)"):
        expected_return(np.zeros(4), np.ones(3) / 3)
    with pytest.raises(ValueError, match=r"initial_state_dist: expected shape \(4,\), got \(2,\)"):
        PolicyEvaluator(p, r, term, np.ones(2) / 2)


# --------------------------------------------------------------------------- properties on random MDPs


def iterative_evaluation(p, r, term, pi, gamma, sweeps=4000):
    r = np.where(term[:, None], 0.0, r)
    v = np.zeros(p.shape[0])
    for _ in range(sweeps):
        v = (pi * (r + gamma * p @ v)).sum(axis=1)
        v[term] = 0.0
    return v


mdp_args = st.tuples(st.integers(0, 2**32 - 1), st.integers(2, 7), st.integers(1, 4), st.floats(0.0, 0.95))


@settings(max_examples=60, deadline=None)
@given(mdp_args)
def test_properties_optimality(mdps, args) -> None:
    seed, n_states, n_actions, gamma = args
    p, r, term, pi = mdps.random_arrays(seed, n_states, n_actions)
    res = value_iteration(p, r, term, gamma=gamma)
    assert res.converged
    # max_a A* = 0 in every state.
    np.testing.assert_allclose(res.advantages.max(axis=1), 0.0, atol=1e-12)
    # Bellman optimality residual.
    q = np.where(term[:, None], 0.0, r + gamma * p @ res.values)
    assert np.max(np.abs(q.max(axis=1) - res.values)) < 1e-9
    # V* ≥ V^π for a random policy, and the greedy policy attains V*.
    v_pi = policy_evaluation(p, r, pi, term, gamma=gamma)
    assert np.all(res.values >= v_pi - 1e-9)
    v_greedy = policy_evaluation(p, r, argmax_policy(res.q_values), term, gamma=gamma)
    np.testing.assert_allclose(v_greedy, res.values, atol=1e-8)
    # Sparse (S·A, S) input gives the same.
    res_sp = value_iteration(sp.csr_matrix(p.reshape(-1, n_states)), r, term, gamma=gamma)
    np.testing.assert_allclose(res_sp.values, res.values, atol=1e-10)


@settings(max_examples=60, deadline=None)
@given(mdp_args)
def test_properties_exact_evaluation_equals_iterative(mdps, args) -> None:
    seed, n_states, n_actions, gamma = args
    p, r, term, pi = mdps.random_arrays(seed, n_states, n_actions)
    v = policy_evaluation(p, r, pi, term, gamma=gamma)
    np.testing.assert_allclose(v, iterative_evaluation(p, r, term, pi, gamma, sweeps=800), atol=1e-8)
    np.testing.assert_array_equal(v[term], 0.0)
    v_sp = policy_evaluation(sp.csr_matrix(p.reshape(-1, n_states)), r, pi, term, gamma=gamma)
    np.testing.assert_allclose(v_sp, v, atol=1e-10)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(2, 6), st.integers(1, 3))
def test_properties_gamma_1_proper_policies(mdps, seed, n_states, n_actions) -> None:
    """At γ = 1 with termination possible from every (s, a), every policy is proper: values are finite,
    match a long iterative evaluation, and V* ≥ V^π."""
    p, r, term, pi = mdps.random_arrays(seed, n_states, n_actions)
    term[-1] = True
    p[term] = np.eye(n_states)[np.flatnonzero(term)][:, None, :]
    leak = 0.3
    p[~term] *= 1 - leak
    p[~term, :, n_states - 1] += leak
    v = policy_evaluation(p, r, pi, term, gamma=1.0)
    np.testing.assert_allclose(v, iterative_evaluation(p, r, term, pi, 1.0, sweeps=400), atol=1e-8)
    res = value_iteration(p, r, term, gamma=1.0)
    assert res.converged and np.all(res.values >= v - 1e-8)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(2, 6))
def test_properties_gamma_1_never_silently_wrong(mdps, seed, n_states) -> None:
    """A policy that can get stuck away from the terminals either raises or (for states not asked
    about) gives nan — never a finite number for a non-terminating start."""
    rng = np.random.default_rng(seed)
    p, r, term, _ = mdps.random_arrays(seed, n_states, 2, dense_terminals=True)
    p[0, 0] = np.eye(n_states)[0]  # action 0 in state 0 is a self-loop
    pi = np.zeros((n_states, 2))
    pi[:, 0] = 1.0
    pi[0] = [1.0, 0.0]
    pi[1:] = rng.dirichlet(np.ones(2), size=n_states - 1)
    with pytest.raises(NonTerminatingPolicyError):
        policy_evaluation(p, r, pi, term, gamma=1.0)


# --------------------------------------------------------------------------- γ = 1 divergence


def test_gamma_1_positive_cycle_is_reported_as_divergence_quickly() -> None:
    """A reachable loop that pays reward has V* = +∞: value iteration stops early (not after
    max_iter sweeps) with converged=False, diverged=True."""
    p, r, term = chain()
    r_loop = r.copy()
    r_loop[1, STAY] = 0.5  # staying in state 1 pays forever
    res = value_iteration(p, r_loop, term, gamma=1.0)
    assert not res.converged and res.diverged and res.n_iter <= 64
    with pytest.raises(ValueError, match=r"no optimal return .* at gamma = 1\.0 \(V\* is infinite"):
        PolicyEvaluator(p, r_loop, term, np.array([0.5, 0.5, 0.0, 0.0]), gamma=1.0)
    # Stochastic: state 0's action 1 returns to 0 w.p. 0.9 (reward +1) and terminates w.p. 0.1, so every
    # policy terminates and V* is finite — no divergence, however slowly it converges ...
    p2 = np.zeros((2, 2, 2))
    p2[0, 0] = [0.0, 1.0]
    p2[0, 1] = [0.9, 0.1]
    p2[1, :, 1] = 1.0
    r2 = np.array([[0.0, 1.0], [0.0, 0.0]])
    term2 = np.array([False, True])
    res = value_iteration(p2, r2, term2, gamma=1.0)
    assert res.converged and not res.diverged and res.values[0] == pytest.approx(10.0)
    # ... but a third action that stays in state 0 for sure with reward +1 makes V* = +∞.
    p3 = np.concatenate([p2, np.zeros((2, 1, 2))], axis=1)
    p3[0, 2, 0] = 1.0
    p3[1, 2, 1] = 1.0
    r3 = np.concatenate([r2, [[1.0], [0.0]]], axis=1)
    res = value_iteration(p3, r3, term2, gamma=1.0, max_iter=10_000)
    assert not res.converged and res.diverged and res.n_iter <= 64


def test_gamma_1_periodic_positive_cycle_and_trapped_states() -> None:
    """A 2-cycle paying +2 then −1 (gain ½ per step, values oscillate upwards) is proven divergent; a
    zero-reward loop is not (V* finite); states that can never terminate and lose reward on every loop
    (V* = −∞, e.g. a walled-in house) do not stop the sweeps the other states need."""
    # States 0 <-> 1 (action 0), action 1 from state 0 enters the terminal 2 with reward 5.
    p = np.zeros((3, 2, 3))
    p[0, 0, 1] = p[1, 0, 0] = p[1, 1, 0] = 1.0
    p[0, 1, 2] = 1.0
    p[2, :, 2] = 1.0
    term = np.array([False, False, True])
    r = np.array([[2.0, 5.0], [-1.0, -1.0], [0.0, 0.0]])
    res = value_iteration(p, r, term, gamma=1.0, max_iter=10_000)
    assert res.diverged and not res.converged
    # Stochastic (no value bound applies): from 0 the loop action stays w.p. ½; the class {0, 1} has
    # stationary distribution (2/3, 1/3) and gain 2·2/3 − 1/3 = 1 > 0.
    stochastic = p.copy()
    stochastic[0, 0] = [0.5, 0.5, 0.0]
    res = value_iteration(sp.csr_matrix(stochastic.reshape(6, 3)), r, term, gamma=1.0, max_iter=10_000)
    assert res.diverged and not res.converged and res.n_iter <= 64
    r_zero = np.array([[1.0, 5.0], [-1.0, -1.0], [0.0, 0.0]])  # the loop nets 0: V*(0) = 5
    res = value_iteration(p, r_zero, term, gamma=1.0, max_iter=10_000)
    assert res.converged and not res.diverged
    np.testing.assert_array_equal(res.values, [5.0, 4.0, 0.0])
    # Trapped: states 0 and 1 only reach each other and every move costs; state 3 walks to the
    # terminal 2 in one step (reward 4) or stays (reward −1).
    trapped = np.zeros((4, 2, 4))
    trapped[0, :] = [0.5, 0.5, 0.0, 0.0]
    trapped[1, :] = [0.5, 0.5, 0.0, 0.0]
    trapped[2, :, 2] = 1.0
    trapped[3, 0, 2] = trapped[3, 1, 3] = 1.0
    r_trap = np.array([[-1.0, -1.0], [-2.0, -2.0], [0.0, 0.0], [4.0, -1.0]])
    term4 = np.array([False, False, True, False])
    res = value_iteration(trapped, r_trap, term4, gamma=1.0, max_iter=2000)
    assert not res.diverged and not res.converged and res.n_iter == 2000
    assert res.values[3] == 4.0 and res.values[0] < -1000


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(2, 6), st.integers(1, 3))
def test_properties_gamma_1_divergence_is_detected_exactly(seed, n_states, n_actions) -> None:
    """Deterministic MDPs with integer rewards: ``diverged`` agrees with a long plain value iteration
    (some V_n beyond S·max(R, 0) after 1500 sweeps, which only a reachable paying loop allows); when
    converged the values satisfy the Bellman equation."""
    rng = np.random.default_rng(seed)
    targets = rng.integers(n_states, size=(n_states, n_actions))
    p = np.eye(n_states)[targets]
    term = rng.random(n_states) < 0.3
    p[term] = np.eye(n_states)[np.flatnonzero(term)][:, None, :]
    r = rng.integers(-3, 4, size=(n_states, n_actions)).astype(float)
    r[term] = 0.0
    v = np.zeros(n_states)
    for _ in range(1500):
        v = np.where(term, 0.0, (r + p @ v).max(axis=1))
    oracle = v.max() > n_states * max(r.max(), 0.0) + 1e-9
    res = value_iteration(p, r, term, gamma=1.0, max_iter=2000)
    assert res.diverged == oracle
    if res.converged:
        q = np.where(term[:, None], 0.0, r + p @ res.values)
        np.testing.assert_allclose(q.max(axis=1), res.values, atol=1e-9)


@pytest.mark.parametrize("seed", range(5))
def test_slow_discounted_convergence_is_finished_exactly_and_early(seed: int) -> None:
    """γ = 0.999 with loops that pay (a learned-reward situation): plain value iteration would need
    ~23,000 sweeps to reach tol; the policy-iteration switch stops far earlier with exact values."""
    rng = np.random.default_rng(seed)
    n_states = 30
    p = np.eye(n_states)[rng.integers(n_states, size=(n_states, 4))]  # deterministic, full of loops
    term = np.zeros(n_states, dtype=bool)
    term[-1] = True
    p[-1] = np.eye(n_states)[-1]
    r = rng.normal(size=(n_states, 4))
    res = value_iteration(p, r, term, gamma=0.999)
    assert res.converged and res.n_iter <= 4096
    q = np.where(term[:, None], 0.0, r + 0.999 * p @ res.values)
    assert np.max(np.abs(q.max(axis=1) - res.values)) < 1e-9 * max(1.0, np.abs(res.values).max())
    slow = value_iteration(p, r, term, gamma=0.999, exact=False, tol=1e-9, max_iter=100_000)
    assert slow.n_iter > 4 * res.n_iter
    np.testing.assert_allclose(res.values, slow.values, atol=1e-5)


# --------------------------------------------------------------------------- the solve core, Q*, evaluator


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(2, 7), st.integers(1, 4), st.floats(0.0, 0.99))
def test_one_solve_core_batched_equals_one_by_one_and_sparse_equals_dense(
    mdps, seed, n_states, n_actions, gamma
):
    """solve_policy_systems: a batch of policies gives each policy's own solve, dense and sparse agree,
    and the solution satisfies (I − γ P_π) X = b off the terminals with X = 0 on them."""
    p, _, term, _ = mdps.random_arrays(seed, n_states, n_actions)
    rng = np.random.default_rng(seed)
    pols = rng.dirichlet(np.ones(n_actions), size=(3, n_states))
    rhs = rng.normal(size=(3, n_states, 2))
    x = solve_policy_systems(p, pols, rhs, term, gamma)
    for i in range(3):
        np.testing.assert_array_equal(
            solve_policy_systems(p, pols[i : i + 1], rhs[i : i + 1], term, gamma)[0], x[i]
        )
        p_pi = np.einsum("sa,sat->st", pols[i], p)
        keep = ~term
        lhs = x[i][keep] - gamma * p_pi[np.ix_(keep, keep)] @ x[i][keep]
        np.testing.assert_allclose(lhs, rhs[i][keep], atol=1e-8)
    np.testing.assert_array_equal(x[:, term], 0.0)
    sparse = solve_policy_systems(sp.csr_matrix(p.reshape(-1, n_states)), pols, rhs, term, gamma)
    np.testing.assert_allclose(sparse, x, atol=1e-9)


def test_optimal_q_values_and_warm_policy_iteration(mdps) -> None:
    p, r, term, _ = mdps.random_arrays(3, 6, 3)
    q = optimal_q_values(p, r, term, 0.9)
    np.testing.assert_allclose(q, value_iteration(p, r, term, 0.9).q_values, atol=1e-9)
    res = warm_policy_iteration(p, r, term, 0.9, np.zeros(6, dtype=np.int64), 100)
    assert res.converged and res.residual <= 1e-12
    np.testing.assert_allclose(res.q_values, q, atol=1e-12)
    # At γ = 1 (value iteration) it agrees with a long sweep on a terminating chain.
    pc, rc, tc = chain()
    np.testing.assert_allclose(optimal_q_values(pc, rc, tc, 1.0), value_iteration(pc, rc, tc, 1.0).q_values)


def test_evaluator_from_any_tabular_mdp_and_policy_objects(mdps) -> None:
    """PolicyEvaluator.from_mdp reads a hand-made MDP (true reward φ̄ w) and scores tables and policy
    objects alike."""
    from rlhf.policies import TabularPolicy

    mdp = mdps.grid_mdp()
    ev = PolicyEvaluator.from_mdp(mdp)
    np.testing.assert_allclose(ev.reward_matrix, mdp.reward_matrix)
    assert ev.scaled_return(ev.optimal_policy) == pytest.approx(1.0)
    assert ev.scaled_return(TabularPolicy(ev.optimal_policy)) == pytest.approx(1.0)
    assert ev.scaled_return(uniform_random_policy(mdp.n_states, 4)) == pytest.approx(0.0, abs=1e-12)
