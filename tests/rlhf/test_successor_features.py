"""Successor features, policy iteration and the policy set Π (Algorithm 1, Eq. 7; REFERENCE A4)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rlhf.evaluation import PolicyEvaluator
from rlhf.labelers import regret
from rlhf.learners import RegretLearner
from rlhf.models import SuccessorFeatureRegret, TabularScore
from rlhf.planning import (
    NonTerminatingPolicyError,
    max_entropy_optimal_policy,
    policy_evaluation,
    policy_iteration,
    q_values,
    value_iteration,
)
from rlhf.segments import sample_segments
from rlhf.successor_features import (
    PolicySet,
    generate_policy_set,
    policy_value_operators,
    successor_features,
)
from rlhf.types import as_tabular_mdp

#: A 5 × 6 grid with coins next to each other (zero-reward loops under the true reward) and two pits.
ROWS = ("..c..X", ".#..#.", "c..cc.", "..X..G", ".c....")


@pytest.fixture(scope="module")
def grid(mdps):
    """A hand-made grid with the delivery domain's ingredients (goal, pits, coins, walls)."""
    return mdps.grid_mdp(ROWS)


@pytest.fixture(scope="module")
def grid_policy_set(grid, mdps):
    return mdps.policy_set(grid, n_policies=30)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), gamma=st.sampled_from([0.0, 0.5, 0.9, 0.999]))
def test_psi_dot_w_equals_exact_policy_evaluation(mdps, seed: int, gamma: float) -> None:
    mdp = mdps.random_mdp(seed)
    rng = np.random.default_rng(seed + 1)
    phi_bar = np.einsum("sat,satk->sak", mdp.transition_matrix, mdp.feature_matrix)
    policies = rng.dirichlet(np.ones(3), size=(4, 7))  # (P, S, A) stochastic policies
    psi_v, psi_q = successor_features(mdp.transition_matrix, phi_bar, policies, mdp.terminal_mask, gamma)
    assert psi_v.shape == (4, 7, 4) and psi_q.shape == (4, 7, 3, 4)
    for w in (mdp.reward_weights, rng.normal(size=4)):
        r = phi_bar @ w
        for i, pi in enumerate(policies):
            v = policy_evaluation(mdp.transition_matrix, r, pi, mdp.terminal_mask, gamma)
            np.testing.assert_allclose(psi_v[i] @ w, v, atol=1e-9)
            np.testing.assert_allclose(
                psi_q[i] @ w, q_values(mdp.transition_matrix, r, v, gamma, mdp.terminal_mask), atol=1e-9
            )
            # Single-policy call gives the same numbers as the batched one.
            single_v, _ = successor_features(mdp.transition_matrix, phi_bar, pi, mdp.terminal_mask, gamma)
            np.testing.assert_allclose(single_v, psi_v[i], atol=1e-12)
    assert np.all(psi_v[:, mdp.terminal_mask] == 0) and np.all(psi_q[:, mdp.terminal_mask] == 0)


def test_successor_representation_matches_tabular_successor_features(mdps) -> None:
    mdp = mdps.random_mdp(3)
    pol = np.random.default_rng(0).dirichlet(np.ones(3), size=(2, 7))
    m = policy_value_operators(mdp.transition_matrix, pol, mdp.terminal_mask, 0.9)
    onehot = np.eye(21).reshape(7, 3, 21)
    psi_v, _ = successor_features(mdp.transition_matrix, onehot, pol, mdp.terminal_mask, 0.9)
    # ψ_V(s)[(s', a')] = M(s, s') π(a'|s') for non-terminal s'.
    expected = np.einsum("pst,pta->psta", m, pol).reshape(2, 7, 21)
    expected.reshape(2, 7, 7, 3)[:, :, mdp.terminal_mask] = 0.0
    np.testing.assert_allclose(psi_v, expected, atol=1e-12)


def test_terminal_entering_features_are_counted() -> None:
    # s0 --a0--> s1 (terminal), φ = (1, 0); s0 --a1--> s0 (loop), φ = (0, 1).
    p = np.zeros((2, 2, 2))
    p[0, 0, 1] = 1.0
    p[0, 1, 0] = 1.0
    p[1, :, 1] = 1.0
    phi = np.zeros((2, 2, 2))
    phi[0, 0] = (1.0, 0.0)
    phi[0, 1] = (0.0, 1.0)
    phi[1] = 5.0  # rows of terminal states are ignored (absorbing)
    term = np.array([False, True])
    pi = np.array([[1.0, 0.0], [0.5, 0.5]])
    psi_v, psi_q = successor_features(p, phi, pi, term, gamma=1.0)
    np.testing.assert_array_equal(psi_v, [[1.0, 0.0], [0.0, 0.0]])
    np.testing.assert_array_equal(psi_q[0], [[1.0, 0.0], [1.0, 1.0]])


def test_goal_reward_is_in_the_optimal_successor_features(mdps) -> None:
    grid = mdps.grid_mdp()
    ev = PolicyEvaluator.from_mdp(grid)
    psi_v, _ = successor_features(
        grid.transition_matrix, grid.expected_features, ev.optimal_policy, grid.terminal_mask
    )
    np.testing.assert_allclose(psi_v @ grid.reward_weights, ev.optimal.values, atol=1e-9)
    s = 14  # (2, 4), above the goal at (3, 4)
    assert psi_v[s] @ grid.reward_weights == pytest.approx(10.0)  # the reference's SFs give 0 here
    assert psi_v[s][1] == pytest.approx(1.0)  # the goal feature of the terminal-entering transition


def test_gamma_one_non_terminating_policy_is_refused() -> None:
    p = np.zeros((2, 1, 2))
    p[0, 0, 0] = 1.0  # loops forever
    p[1, 0, 1] = 1.0
    with pytest.raises(NonTerminatingPolicyError, match="never terminates"):
        successor_features(p, np.ones((2, 1, 1)), np.ones((2, 1)), np.array([False, True]), gamma=1.0)


def test_shape_validation(mdps) -> None:
    mdp = mdps.random_mdp(0)
    with pytest.raises(ValueError, match="expected_features"):
        successor_features(
            mdp.transition_matrix, np.zeros((7, 2, 3)), np.full((7, 3), 1 / 3), mdp.terminal_mask
        )
    with pytest.raises(ValueError, match="policy"):
        successor_features(
            mdp.transition_matrix, np.zeros((7, 3, 3)), np.full((7, 3), 0.5), mdp.terminal_mask
        )


@pytest.mark.parametrize("gas", [-1.0, 1.0])  # +1 gas: optimal policies loop forever (values ~ 1/(1-γ))
def test_policy_iteration_equals_value_iteration(grid, gas: float) -> None:
    w = np.array([gas, 10, -10, 1.0])
    r = grid.expected_features @ w
    q, acts = policy_iteration(grid.transition_matrix, r, grid.terminal_mask, 0.999)
    vi = value_iteration(grid.transition_matrix, r, grid.terminal_mask, 0.999)
    np.testing.assert_allclose(q, vi.q_values, atol=1e-7 * max(1.0, np.abs(q).max()))
    assert np.all(q[np.arange(q.shape[0]), acts] >= q.max(axis=1) - 1e-8)


def test_gpi_lower_bound_and_exclusion(grid, grid_policy_set) -> None:
    ps = grid_policy_set
    assert 1 <= len(ps) <= 30
    ev = PolicyEvaluator.from_mdp(grid)
    assert not ps.contains(ev.optimal_policy)  # Π excludes π* of the true reward
    psi_v, _ = ps.successor_features(grid.transition_matrix, grid.expected_features, grid.terminal_mask)
    rng = np.random.default_rng(1)
    for w in [grid.reward_weights, *rng.normal(scale=10, size=(5, 4))]:
        q_star, _ = policy_iteration(grid.transition_matrix, grid.expected_features @ w, grid.terminal_mask)
        v_star = q_star.max(axis=1)
        v_pi = psi_v @ w  # (P, S)
        assert np.all(v_pi.max(axis=0) <= v_star + 1e-8)  # GPI: hard max over Π ≤ V*
        soft = (np.exp((v_pi - v_pi.max(0)) / 1e-3) / np.exp((v_pi - v_pi.max(0)) / 1e-3).sum(0) * v_pi).sum(
            0
        )
        assert np.all(soft <= v_star + 1e-8)
    # Without π* the approximation is strictly below V* somewhere under the true reward.
    assert np.any((psi_v @ grid.reward_weights).max(axis=0) < ev.optimal.values - 1e-6)


def test_adding_optimal_policy_makes_sf_regret_exact(grid, grid_policy_set) -> None:
    ev = PolicyEvaluator.from_mdp(grid)
    with_opt = grid_policy_set.with_policies(ev.optimal_policy)
    kwargs = {"init_params": grid.reward_weights, "device": "cpu"}
    sf = RegretLearner(grid, policy_set=with_opt, temperature=0.0, **kwargs)
    np.testing.assert_allclose(sf.values(), ev.optimal.values, atol=1e-9)
    np.testing.assert_allclose(sf.advantage_matrix(), ev.optimal.advantages, atol=1e-9)
    segs = sample_segments(
        grid.transition_matrix, 500, np.random.default_rng(2), start_dist=grid.initial_state_dist
    )
    exact_regret = regret(segs, ev.optimal.advantages)
    np.testing.assert_allclose(-segs.returns(sf.advantage_matrix()), exact_regret, atol=1e-8)
    # The default low-temperature softmax is within T·log|Π| of the hard max.
    soft = RegretLearner(grid, policy_set=with_opt, **kwargs)
    assert np.max(np.abs(soft.values() - ev.optimal.values)) < 1e-3 * np.log(len(with_opt)) + 1e-9
    # Without π* the SF regret is not the exact regret.
    without = RegretLearner(grid, policy_set=grid_policy_set, temperature=0.0, **kwargs)
    assert np.max(np.abs(-segs.returns(without.advantage_matrix()) - exact_regret)) > 1e-3


def test_generate_policy_set_is_seeded_and_deduplicated(grid) -> None:
    args = (
        grid.transition_matrix,
        grid.expected_features,
        grid.terminal_mask,
        grid.reward_weights,
    )
    a = generate_policy_set(*args, np.random.default_rng(5), n_policies=10)
    b = generate_policy_set(*args, np.random.default_rng(5), n_policies=10)
    np.testing.assert_array_equal(a.policies, b.policies)
    assert len(a) == 10
    flat = a.policies.reshape(len(a), -1)
    assert len(np.unique(flat, axis=0)) == len(a)
    # Every policy is max-entropy optimal for its recorded weights.
    for pi, w in zip(a.policies, a.weights):
        q, _ = policy_iteration(grid.transition_matrix, grid.expected_features @ w, grid.terminal_mask)
        np.testing.assert_allclose(pi, max_entropy_optimal_policy(q), atol=1e-12)
    # A single weight value gives at most one policy, then stops after max_duplicates duplicates.
    one = generate_policy_set(*args, np.random.default_rng(0), weight_values=(1.0,), max_duplicates=3)
    assert len(one) == 1


def test_policy_set_save_load(tmp_path, grid_policy_set) -> None:
    path = tmp_path / "pi"
    grid_policy_set.save(path)
    assert sorted(p.name for p in path.iterdir()) == ["arrays.npz", "config.json"]
    back = PolicySet.load(path)
    np.testing.assert_array_equal(back.policies, grid_policy_set.policies)
    np.testing.assert_array_equal(back.weights, grid_policy_set.weights)
    assert back.gamma == grid_policy_set.gamma
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "config.json").write_text('{"class": "QLearning", "format_version": 2}')
    with pytest.raises(ValueError, match="holds a 'QLearning', expected PolicySet"):
        PolicySet.load(tmp_path / "bad")
    (path / "arrays.npz").write_bytes(b"PK\x03\x04 not a zip")
    with pytest.raises(ValueError, match=r"arrays\.npz: (corrupt|not an \.npz)"):
        PolicySet.load(path)


def test_sparse_small_transitions_give_the_dense_successor_features(grid, grid_policy_set) -> None:
    """A sparse (S·A, S) transition matrix is densified for the solve: the same numbers."""
    import scipy.sparse as sp

    p = grid.transition_matrix
    sparse = sp.csr_matrix(p.reshape(-1, p.shape[0]))
    pol = grid_policy_set.policies[:3]
    dense_psi, _ = successor_features(p, grid.expected_features, pol, grid.terminal_mask)
    sparse_psi, _ = successor_features(sparse, grid.expected_features, pol, grid.terminal_mask)
    np.testing.assert_array_equal(sparse_psi, dense_psi)
    np.testing.assert_array_equal(
        policy_value_operators(sparse, pol, grid.terminal_mask),
        policy_value_operators(p, pol, grid.terminal_mask),
    )


def test_successor_feature_model_with_a_tabular_reward_equals_its_successor_representation(
    grid, grid_policy_set
):
    """SuccessorFeatureRegret with a tabular r̂ computes V^π = M_π R̂_π: the same as ψ of one-hot features."""
    import torch

    a = as_tabular_mdp(grid)
    table = np.random.default_rng(0).normal(size=(a.n_states, a.n_actions))
    table[a.terminal_mask] = 0.0
    model = SuccessorFeatureRegret(
        TabularScore(a.n_states, a.n_actions, a.terminal_mask, table), a, grid_policy_set
    )
    onehot = np.eye(a.n_states * a.n_actions).reshape(a.n_states, a.n_actions, -1)
    psi_v, _ = successor_features(a.transition, onehot, grid_policy_set.policies, a.terminal_mask)
    with torch.no_grad():
        v_pi = model.policy_values(model.reward.flat_score_table()).numpy()
    np.testing.assert_allclose(v_pi, psi_v @ table.ravel(), atol=1e-9)
