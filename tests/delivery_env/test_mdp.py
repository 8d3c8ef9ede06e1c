"""Compiled delivery MDPs: movement rules, bumps, absorbing terminals, slip, and the delivery task's known
answers (REFERENCE A1, A5)."""

from __future__ import annotations

import numpy as np
import pytest

from delivery_env.board import DELIVERY_REWARD_WEIGHTS, ENTER_FEATURES, Board, Tile, delivery_task
from delivery_env.mdp import DeliveryMDP, compile_board
from rlhf.evaluation import PolicyEvaluator
from rlhf.planning import (
    NonTerminatingPolicyError,
    max_entropy_optimal_policy,
    policy_evaluation,
    uniform_random_policy,
    value_iteration,
)

UP, DOWN, LEFT, RIGHT = range(4)
GAS = np.array([1.0, 0, 0, 0, 0, 0])
MUD = np.array([0.0, 0, 0, 0, 0, 1])
ZERO = np.zeros(6)

# REFERENCE A1: V* of the delivery task at γ = 1 (house and terminal cells are 0 there).
A1_V_STAR = np.array(
    [
        [34, 34, 35, 36, 36, 36, 37, 38, 39, 40],
        [35, 35, 36, 37, 36, 37, 38, 39, 40, 42],
        [36, 36, 0, 38, 37, 38, 39, 41, 42, 44],
        [36, 37, 39, 39, 0, 0, 0, 43, 44, 45],
        [37, 39, 40, 40, 41, 42, 43, 44, 45, 46],
        [39, 40, 40, 41, 42, 43, 44, 45, 46, 47],
        [39, 0, 40, 0, 42, 0, 45, 46, 47, 48],
        [40, 40, 41, 42, 43, 44, 45, 46, 48, 50],
        [40, 41, 42, 43, 44, 45, 46, 48, 50, 0],
        [41, 42, 43, 44, 45, 46, 48, 49, 50, 50],
    ],
    dtype=float,
)

# REFERENCE A1: the pickled reward_function[row][col] = (up, down, left, right); the one entry that
# set_custom_reward_function recomputes, (6, 0, right), is corrected from -1 to -2 below.
A1_REWARD_TABLE = """
-1,-1,-1,-1 | -1,-1,-1,-2 | -1,-1,-1,-1 | -1,-1,-2,-1 | -1,0,-1,-1 | -1,-1,-1,-1 | -1,-1,-1,-1 | -1,-1,-1,-1 | -1,-1,-1,-1 | -1,-2,-1,-1
-1,-1,-1,-1 | -1,-1,-1,-1 | -2,-50,-1,-1 | -1,-1,-1,0 | -1,-1,-1,-1 | -1,-1,0,-1 | -1,-1,-1,-1 | -1,-2,-1,-1 | -1,-2,-1,-2 | -1,-2,-1,-2
-1,0,-1,-1 | -1,-1,-1,-50 | 0,0,0,0 | -1,-1,-50,-1 | 0,-1,-1,-1 | -1,-50,-1,-1 | -1,-50,-1,-2 | -1,-2,-1,-2 | -1,-2,-2,-2 | -2,-1,-2,-2
-1,-2,-1,-1 | -1,-2,0,-2 | -50,-1,-1,-1 | -1,-1,-2,-1 | -1,-1,-1,-50 | 0,0,0,0 | 0,0,0,0 | -2,-1,-50,-2 | -2,-1,-2,-1 | -2,-1,-2,-1
0,-2,-2,-2 | -1,-1,-2,-1 | -2,0,-2,-1 | -1,-1,-1,-1 | -1,-1,-1,-1 | -50,-1,-1,-1 | -50,-1,-1,-1 | -2,-1,-1,-1 | -2,-1,-1,-1 | -1,-1,-1,-1
-2,-2,-2,-1 | -2,-1,-2,0 | -1,-1,-1,-1 | -1,-50,0,-1 | -1,-2,-1,-1 | -1,-1,-1,-1 | -1,-1,-1,-1 | -1,-1,-1,-1 | -1,-1,-1,-1 | -1,-1,-1,-1
-2,-1,-2,-1 | -1,0,-2,-1 | 0,-1,-1,-50 | 0,0,0,0 | -1,-1,-50,-1 | -1,-1,-2,-1 | -1,-1,-1,-1 | -1,-1,-1,-1 | -1,-2,-1,-1 | -1,-2,-1,-1
-2,-1,-1,0 | -1,-1,-1,-1 | -1,-2,0,-1 | -50,-1,-1,-1 | -2,-1,-1,-1 | -1,-1,-1,-1 | -1,-1,-1,-1 | -1,-2,-1,-2 | -1,-2,-1,-2 | -1,50,-2,-2
-1,-1,-1,-1 | 0,-1,-1,-2 | -1,-1,-1,-1 | -1,-1,-2,-1 | -1,-1,-1,-1 | -1,-1,-1,-1 | -1,-2,-1,-2 | -1,-1,-1,-2 | -2,-1,-2,50 | 0,0,0,0
-1,-1,-1,-1 | -1,-1,-1,-1 | -2,-1,-1,-1 | -1,-1,-1,-1 | -1,-1,-1,-1 | -1,-1,-1,-2 | -1,-1,-1,-1 | -2,-1,-2,-1 | -2,-1,-1,0 | 50,-1,-1,-1
"""


def _a1_reward_table() -> np.ndarray:
    rows = [line for line in A1_REWARD_TABLE.strip().splitlines()]
    table = np.array([[[float(v) for v in cell.split(",")] for cell in row.split("|")] for row in rows])
    table[6, 0, RIGHT] = -2.0  # REFERENCE A1 bug 2: recomputed value
    return table.reshape(100, 4)


@pytest.fixture(scope="module")
def delivery() -> DeliveryMDP:
    return compile_board(delivery_task())


def _one_step(rows: list[str], start: tuple[int, int], action: int, slip: float = 0.0):
    board = Board.from_strings(rows)
    mdp = compile_board(board, slip=slip)
    s = board.state(*start)
    return board, mdp, s


# --------------------------------------------------------------------------- entering cells


@pytest.mark.parametrize("tile", [t for t in Tile if not t.is_blocking])
def test_entering_each_tile_collects_its_features(tile: Tile) -> None:
    board = Board.from_codes([[Tile.BLANK, tile, Tile.GOAL]])
    mdp = compile_board(board)
    s2 = int(mdp.next_states[0, RIGHT, 0])
    assert s2 == 1
    np.testing.assert_array_equal(mdp.next_features[0, RIGHT, 0], ENTER_FEATURES[tile])
    np.testing.assert_array_equal(mdp.feature_matrix[0, RIGHT, 1], ENTER_FEATURES[tile])
    assert mdp.reward_matrix[0, RIGHT] == ENTER_FEATURES[tile] @ DELIVERY_REWARD_WEIGHTS


def test_mud_coin_of_the_delivery_task_gives_coin_plus_mud(delivery: DeliveryMDP) -> None:
    s, s2 = 7 * 10 + 6, 7 * 10 + 7  # (7,6) -> right -> (7,7) mud+coin
    np.testing.assert_array_equal(delivery.feature_matrix[s, RIGHT, s2], [0, 0, 0, 1, 0, 1])
    np.testing.assert_array_equal(delivery.features(s, RIGHT, s2), [0, 0, 0, 1, 0, 1])
    assert delivery.reward_matrix[s, RIGHT] == -1.0
    # Bumping is impossible from (7,7), so check a bump on a mud+coin cell elsewhere: mud part only.
    m = compile_board(Board.from_strings(["c.G"]))
    np.testing.assert_array_equal(m.next_features[0, UP, 0], MUD)


# --------------------------------------------------------------------------- bumps


@pytest.mark.parametrize(
    ("rows", "start", "action", "expected"),
    [
        (["..G"], (0, 0), UP, GAS),  # edge, blank
        (["..G"], (0, 0), LEFT, GAS),
        (["~.G"], (0, 0), LEFT, MUD),  # edge, standing on mud
        (["C.G"], (0, 0), UP, GAS),  # on a coin: the coin is not re-collected
        (["R.G"], (0, 0), DOWN, GAS),  # on a road block: not re-collected
        (["r.G"], (0, 0), DOWN, MUD),  # on mud+road block: mud only
        ([".HG"], (0, 0), RIGHT, GAS),  # into a house
        (["~hG"], (0, 0), RIGHT, MUD),  # into a mud+house, standing on mud
        (["CHG"], (0, 0), RIGHT, GAS),
    ],
)
def test_bump_stays_and_costs_only_gas_or_mud(rows, start, action, expected) -> None:
    _, mdp, s = _one_step(rows, start, action)
    assert int(mdp.next_states[s, action, 0]) == s
    np.testing.assert_array_equal(mdp.next_features[s, action, 0], expected)
    assert mdp.transition_matrix[s, action, s] == 1.0


def test_delivery_reward_matrix_equals_reference_table(delivery: DeliveryMDP) -> None:
    table = _a1_reward_table()
    keep = ~delivery.board.blocking_mask.ravel()  # house rows of the pickle are never used
    np.testing.assert_array_equal(delivery.reward_matrix[keep], table[keep])
    assert delivery.reward_matrix[6 * 10 + 0, RIGHT] == -2.0  # mud cell bumping into the house at (6,1)


# --------------------------------------------------------------------------- terminals, slip, arrays


@pytest.mark.parametrize("slip", [0.0, 0.4])
def test_terminal_states_are_absorbing(delivery: DeliveryMDP, slip: float) -> None:
    mdp = delivery if slip == 0.0 else compile_board(delivery_task(), slip=slip)
    term = np.flatnonzero(mdp.terminal_mask)
    assert sorted(term.tolist()) == [22, 35, 36, 63, 89]
    for s in term:
        np.testing.assert_array_equal(mdp.transition_matrix[s], np.eye(100)[[s] * 4])
        np.testing.assert_array_equal(mdp.feature_matrix[s], 0.0)
        np.testing.assert_array_equal(mdp.reward_matrix[s], 0.0)


def test_slip_probabilities() -> None:
    board = Board.from_strings(["...", "...", "..G"])
    p = 0.3
    mdp = compile_board(board, slip=p)
    centre = board.state(1, 1)
    P = mdp.transition_matrix
    np.testing.assert_allclose(P[centre, RIGHT, board.state(1, 2)], 1 - p)
    for cell in [(0, 1), (2, 1), (1, 0)]:
        np.testing.assert_allclose(P[centre, RIGHT, board.state(*cell)], p / 3)
    # Corner (0,0), action right: up and left bump back into the corner.
    np.testing.assert_allclose(P[0, RIGHT, 1], 1 - p)
    np.testing.assert_allclose(P[0, RIGHT, 3], p / 3)
    np.testing.assert_allclose(P[0, RIGHT, 0], 2 * p / 3)
    np.testing.assert_allclose(P.sum(axis=2), 1.0)
    np.testing.assert_allclose(mdp.next_probs.sum(axis=2), 1.0)
    # Expected features mix the branches: from the corner moving right, 1/3 of p bumps twice.
    np.testing.assert_allclose(mdp.expected_features[0, RIGHT], GAS)
    np.testing.assert_allclose(mdp.reward_matrix, mdp.expected_features @ mdp.reward_weights)
    np.testing.assert_allclose(mdp.transition_sparse.toarray().reshape(9, 4, 9), P)
    assert not mdp.is_deterministic and compile_board(board).is_deterministic


def test_arrays_consistent_and_read_only(delivery: DeliveryMDP) -> None:
    P, F = delivery.transition_matrix, delivery.feature_matrix
    assert P.shape == (100, 4, 100) and F.shape == (100, 4, 100, 6)
    np.testing.assert_allclose(np.einsum("sat,satk->sak", P, F), delivery.expected_features)
    assert delivery.initial_state_dist.sum() == pytest.approx(1.0)
    assert np.count_nonzero(delivery.initial_state_dist) == 92
    for arr in (
        P,
        F,
        delivery.reward_matrix,
        delivery.terminal_mask,
        delivery.initial_state_dist,
        delivery.reward_weights,
    ):
        assert not arr.flags.writeable
    other = delivery.with_reward_weights(np.ones(6))
    np.testing.assert_array_equal(other.transition_matrix, P)
    np.testing.assert_allclose(other.reward_matrix, delivery.expected_features.sum(axis=2))


def test_bad_weights_and_slip() -> None:
    b = delivery_task()
    with pytest.raises(ValueError, match=r"reward_weights: expected 6 finite numbers .* got shape \(5,\)"):
        compile_board(b, np.ones(5))
    with pytest.raises(ValueError, match=r"slip: expected a probability in \[0, 1\], got 1.5"):
        compile_board(b, slip=1.5)
    with pytest.raises(ValueError, match=r"slip: expected a probability in \[0, 1\], got nan"):
        compile_board(b, slip=float("nan"))
    with pytest.raises(ValueError, match=r"slip: expected a probability in \[0, 1\], got 'x'"):
        DeliveryMDP(b, np.ones(6), slip="x")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match=r"board: expected a delivery_env\.Board, got list"):
        compile_board([[0, 1]])  # type: ignore[arg-type]


# --------------------------------------------------------------------------- delivery task known answers


def test_delivery_v_star_gamma_1_equals_reference(delivery: DeliveryMDP) -> None:
    res = value_iteration(
        delivery.transition_matrix, delivery.reward_matrix, delivery.terminal_mask, gamma=1.0
    )
    assert res.converged
    v = res.values.reshape(10, 10)
    houses = delivery.board.blocking_mask
    np.testing.assert_array_equal(v[~houses], A1_V_STAR[~houses])
    assert v[~houses & ~delivery.board.terminal_mask].min() == 34 and v.max() == 50
    # Sparse path gives the same.
    res_sp = value_iteration(
        delivery.transition_sparse, delivery.reward_matrix, delivery.terminal_mask, gamma=1.0
    )
    np.testing.assert_array_equal(res_sp.values, res.values)


def test_delivery_returns_at_gamma_0999(delivery: DeliveryMDP) -> None:
    ev = PolicyEvaluator.from_mdp(delivery)
    assert ev.gamma == 0.999
    assert ev.optimal_return == pytest.approx(41.208, abs=5e-4)
    assert ev.random_return == pytest.approx(-71.257, abs=5e-4)  # exact; the reference's iterative −71.241
    assert ev.scaled_return(ev.optimal_policy) == pytest.approx(1.0)
    assert ev.scaled_return(uniform_random_policy(100, 4)) == pytest.approx(0.0, abs=1e-12)
    v = ev.optimal.values.reshape(10, 10)
    start = delivery.board.start_mask
    assert np.max(np.abs(v[start] - A1_V_STAR[start])) <= 0.664 + 1e-3
    assert v[0, 0] == pytest.approx(33.34, abs=5e-3)
    dense = PolicyEvaluator(
        delivery.transition_matrix,
        delivery.reward_matrix,
        delivery.terminal_mask,
        delivery.initial_state_dist,
    )
    assert dense.optimal_return == pytest.approx(ev.optimal_return, abs=1e-9)
    assert dense.random_return == pytest.approx(ev.random_return, abs=1e-9)


def test_delivery_optimal_policy_terminates_at_gamma_1(delivery: DeliveryMDP) -> None:
    res = value_iteration(
        delivery.transition_matrix, delivery.reward_matrix, delivery.terminal_mask, gamma=1.0
    )
    pi = max_entropy_optimal_policy(res.q_values)
    v = policy_evaluation(
        delivery.transition_matrix, delivery.reward_matrix, pi, delivery.terminal_mask, gamma=1.0
    )
    start = delivery.board.start_mask.ravel()
    np.testing.assert_allclose(v[start], A1_V_STAR.ravel()[start], atol=1e-9)
    # Bumping into the top-left corner forever never terminates.
    stay = np.zeros((100, 4))
    stay[:, UP] = 1.0
    with pytest.raises(NonTerminatingPolicyError, match="never terminates"):
        policy_evaluation(
            delivery.transition_matrix, delivery.reward_matrix, stay, delivery.terminal_mask, gamma=1.0
        )
