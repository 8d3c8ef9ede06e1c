"""Compile a :class:`~delivery_env.board.Board` into the arrays of a tabular MDP.

The movement rules of the delivery domain live here and nowhere else (SPEC §6, REFERENCE A1):

* actions ``0`` up (row − 1), ``1`` down (row + 1), ``2`` left (col − 1), ``3`` right (col + 1);
* a move into a free cell enters it and collects that cell's features (:data:`ENTER_FEATURES`);
* a move off the grid or into a house leaves the agent in place and costs only the gas/mud part of the
  current cell's features (:data:`BUMP_MASK`); coins and road blocks are never re-collected by a bump;
* goal and sheep cells are terminal: entering one ends the episode, and from then on the agent is in an
  absorbing state (self-loop, zero features, zero reward);
* with ``slip = p`` the intended move happens with probability ``1 − p``, and each of the three other
  directions with probability ``p / 3``.

Because every move changes the cell unless it bumps, φ(s, a, s') depends only on ``(s, s')``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from delivery_env.board import (
    BUMP_MASK,
    DELIVERY_REWARD_WEIGHTS,
    ENTER_FEATURES,
    FEATURE_NAMES,
    N_FEATURES,
    Board,
)

ACTION_NAMES: tuple[str, ...] = ("up", "down", "left", "right")
ACTION_DELTAS: NDArray[np.int64] = np.array([(-1, 0), (1, 0), (0, -1), (0, 1)], dtype=np.int64)
"""``(4, 2)``: the ``(d_row, d_col)`` of each action."""
ACTION_DELTAS.flags.writeable = False
N_ACTIONS = 4


def _readonly(a: NDArray[Any]) -> NDArray[Any]:
    a.flags.writeable = False
    return a


def move_targets(board: Board) -> NDArray[np.int64]:
    """``(S, A)``: the state each action leads to when it is not slipped (itself on a bump).

    Terminal states map to themselves (absorbing).
    """
    h, w = board.shape
    rows, cols = np.divmod(np.arange(h * w), w)
    r2 = rows[:, None] + ACTION_DELTAS[None, :, 0]
    c2 = cols[:, None] + ACTION_DELTAS[None, :, 1]
    inside = (r2 >= 0) & (r2 < h) & (c2 >= 0) & (c2 < w)
    target = np.where(
        inside, np.clip(r2, 0, h - 1) * w + np.clip(c2, 0, w - 1), rows[:, None] * w + cols[:, None]
    )
    blocked = board.blocking_mask.ravel()[target]
    here = np.arange(h * w)[:, None]
    target = np.where(blocked, here, target)
    terminal = board.terminal_mask.ravel()
    target[terminal] = here[terminal]
    return target


def _transition_features(
    codes: NDArray[np.int64], terminal: NDArray[np.bool_], s: NDArray[np.int64], s2: NDArray[np.int64]
) -> NDArray[np.float64]:
    """φ(s, s') ``(..., K)``: the entered cell's features, or on a bump the gas/mud part of the current
    cell's; zero from a terminal (absorbing) state."""
    enter = ENTER_FEATURES[codes[s2]]
    bump = ENTER_FEATURES[codes[s]] * BUMP_MASK
    out = np.where((s2 == s)[..., None], bump, enter)
    return np.where(terminal[s][..., None], 0.0, out)


@dataclass(frozen=True, eq=False)
class DeliveryMDP:
    """The tabular MDP of a board under reward weights ``w``: ``r(s, a, s') = φ(s, a, s')ᵀ w``.

    States are cells, ``state = row * width + col`` (houses are states too, never in D0).
    The compact form ``(next_states, next_probs, next_features)`` has one branch per direction the
    agent may actually move in (1 branch when ``slip == 0``); the dense ``(S, A, S)`` arrays
    :attr:`transition_matrix` and :attr:`feature_matrix` are built from it on first access.
    All arrays are read-only.
    """

    board: Board
    reward_weights: NDArray[np.float64]
    """``(K,)`` reward weights over :data:`FEATURE_NAMES`."""
    slip: float = 0.0
    next_states: NDArray[np.int64] = field(init=False, repr=False)
    """``(S, A, B)``: successor of each branch."""
    next_probs: NDArray[np.float64] = field(init=False, repr=False)
    """``(S, A, B)``: probability of each branch."""
    next_features: NDArray[np.float64] = field(init=False, repr=False)
    """``(S, A, B, K)``: φ of each branch's transition."""

    feature_names: tuple[str, ...] = FEATURE_NAMES

    def __post_init__(self) -> None:
        if not isinstance(self.board, Board):
            raise TypeError(f"board: expected a delivery_env.Board, got {type(self.board).__name__}")
        try:
            slip = float(self.slip)
        except (TypeError, ValueError):
            raise ValueError(f"slip: expected a probability in [0, 1], got {self.slip!r}") from None
        object.__setattr__(self, "slip", slip)
        w = np.asarray(self.reward_weights, dtype=np.float64)
        if w.shape != (N_FEATURES,) or not np.all(np.isfinite(w)):
            raise ValueError(
                f"reward_weights: expected {N_FEATURES} finite numbers {FEATURE_NAMES}, got shape {w.shape}"
            )
        if not (0.0 <= float(self.slip) <= 1.0):
            raise ValueError(f"slip: expected a probability in [0, 1], got {self.slip}")
        object.__setattr__(self, "reward_weights", _readonly(w.copy()))
        board = self.board
        s_count = board.n_states
        here = np.arange(s_count)
        targets = move_targets(board)  # (S, A)
        codes = board.tiles.ravel().astype(np.int64)
        terminal = board.terminal_mask.ravel()

        if self.slip == 0.0:
            ns = targets[:, :, None]
            probs = np.ones((s_count, N_ACTIONS, 1))
        else:
            # Branch d = the direction actually taken.
            ns = np.broadcast_to(targets[:, None, :], (s_count, N_ACTIONS, N_ACTIONS)).copy()
            probs = np.full((N_ACTIONS, N_ACTIONS), self.slip / (N_ACTIONS - 1))
            np.fill_diagonal(probs, 1.0 - self.slip)
            probs = np.broadcast_to(probs, (s_count, N_ACTIONS, N_ACTIONS)).copy()
            # Absorbing states: one certain self-loop.
            probs[terminal] = 0.0
            probs[terminal, :, 0] = 1.0
        feats = _transition_features(codes, terminal, np.broadcast_to(here[:, None, None], ns.shape), ns)
        object.__setattr__(self, "next_states", _readonly(np.ascontiguousarray(ns, dtype=np.int64)))
        object.__setattr__(self, "next_probs", _readonly(np.ascontiguousarray(probs, dtype=np.float64)))
        object.__setattr__(self, "next_features", _readonly(np.ascontiguousarray(feats)))

    # ----------------------------------------------------------------- sizes
    @property
    def n_states(self) -> int:
        return self.board.n_states

    @property
    def n_actions(self) -> int:
        return N_ACTIONS

    @property
    def n_features(self) -> int:
        return N_FEATURES

    @property
    def shape(self) -> tuple[int, int]:
        """Grid shape ``(height, width)``."""
        return self.board.shape

    @property
    def is_deterministic(self) -> bool:
        return self.slip == 0.0

    # ----------------------------------------------------------------- arrays
    @cached_property
    def terminal_mask(self) -> NDArray[np.bool_]:
        """``(S,)``: terminal (absorbing) states."""
        return _readonly(self.board.terminal_mask.ravel().copy())

    @cached_property
    def initial_state_dist(self) -> NDArray[np.float64]:
        """``(S,)``: D0, uniform over cells that are neither terminal nor a house."""
        start = self.board.start_mask.ravel().astype(np.float64)
        return _readonly(start / start.sum())

    @cached_property
    def transition_sparse(self) -> sp.csr_matrix:
        """``(S·A, S)`` sparse transition matrix; row ``s * A + a``."""
        s_count, a_count, b = self.next_states.shape
        rows = np.repeat(np.arange(s_count * a_count), b)
        m = sp.csr_matrix(
            (self.next_probs.ravel(), (rows, self.next_states.ravel())), shape=(s_count * a_count, s_count)
        )
        m.sum_duplicates()
        m.eliminate_zeros()
        return m

    @cached_property
    def transition_matrix(self) -> NDArray[np.float64]:
        """``(S, A, S)``: ``P(s' | s, a)`` (dense; built on first access)."""
        return _readonly(self.transition_sparse.toarray().reshape(self.n_states, N_ACTIONS, self.n_states))

    @cached_property
    def feature_matrix(self) -> NDArray[np.float64]:
        """``(S, A, S, K)``: φ(s, a, s') (dense; built on first access, zero where P = 0)."""
        s_count, a_count, _ = self.next_states.shape
        out = np.zeros((s_count, a_count, s_count, N_FEATURES))
        s_idx = np.broadcast_to(np.arange(s_count)[:, None, None], self.next_states.shape)
        a_idx = np.broadcast_to(np.arange(a_count)[None, :, None], self.next_states.shape)
        keep = self.next_probs > 0
        out[s_idx[keep], a_idx[keep], self.next_states[keep]] = self.next_features[keep]
        return _readonly(out)

    @cached_property
    def expected_features(self) -> NDArray[np.float64]:
        """``(S, A, K)``: ``E[φ(s, a, s')]`` under the transition probabilities."""
        return _readonly(np.einsum("sab,sabk->sak", self.next_probs, self.next_features))

    @cached_property
    def reward_matrix(self) -> NDArray[np.float64]:
        """``(S, A)``: expected reward ``E[φ(s, a, s')ᵀ w]``."""
        return _readonly(self.expected_features @ self.reward_weights)

    def features(
        self,
        state: int | NDArray[np.int64],
        action: int | NDArray[np.int64],
        next_state: int | NDArray[np.int64],
    ) -> NDArray[np.float64]:
        """φ(s, a, s') for arrays of transitions (``(..., K)``), without building the dense tensor."""
        del action  # φ depends on (s, s') only: a move changes the cell unless it bumps.
        codes = self.board.tiles.ravel().astype(np.int64)
        return _transition_features(codes, self.terminal_mask, np.asarray(state), np.asarray(next_state))

    def with_reward_weights(self, reward_weights: NDArray[np.float64]) -> DeliveryMDP:
        """The same board and dynamics under other reward weights."""
        return DeliveryMDP(self.board, reward_weights, slip=self.slip)


def compile_board(
    board: Board, reward_weights: NDArray[np.float64] | None = None, slip: float = 0.0
) -> DeliveryMDP:
    """Compile ``board`` into a :class:`DeliveryMDP` (default weights: the delivery task's)."""
    w = DELIVERY_REWARD_WEIGHTS if reward_weights is None else reward_weights
    return DeliveryMDP(board, np.asarray(w, dtype=np.float64), slip=float(slip))
