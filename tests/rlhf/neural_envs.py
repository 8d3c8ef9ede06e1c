"""Small hand-made envs with known optima for the neural-learner tests (no delivery_env)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray


class Corridor(gym.Env[NDArray[np.float32], int]):
    """``n`` cells in a row; action 0 = left, 1 = right; the right end is terminal.

    Each step costs −1, entering the goal gives +``goal`` instead. Observation ``x / (n − 1)``
    (``Box(0, 1, (1,))``), or the cell index with ``discrete=True``. ``info["state"]`` is the cell.
    Known answers (γ = 1): the optimal policy goes right everywhere; ``A*(s, right) = 0`` and
    ``A*(s, left) = −2`` except at cell 0, where left bumps the wall (``−1``).
    """

    def __init__(self, n: int = 6, goal: float = 10.0, discrete: bool = False, max_steps: int = 30) -> None:
        self.n, self.goal, self.discrete, self.max_steps = n, goal, discrete, max_steps
        self.observation_space: gym.Space[Any] = (
            gym.spaces.Discrete(n) if discrete else gym.spaces.Box(0.0, 1.0, (1,), np.float32)
        )
        self.action_space = gym.spaces.Discrete(2)
        self._s, self._t = 0, 0

    def _obs(self, s: int) -> Any:
        return s if self.discrete else np.array([s / (self.n - 1)], dtype=np.float32)

    def state_observations(self, states: NDArray[np.integer] | None = None) -> NDArray[Any]:
        idx = np.arange(self.n) if states is None else np.asarray(states)
        return np.array([self._obs(int(s)) for s in idx])

    def start_state_options(self, state: int) -> dict[str, Any]:
        return {"start_state": int(state)}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        super().reset(seed=seed)
        if options and "start_state" in options:
            self._s = int(options["start_state"])
        else:
            self._s = int(self.np_random.integers(0, self.n - 1))
        self._t = 0
        return self._obs(self._s), {"state": self._s}

    def step(self, action: int) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        s = max(0, self._s - 1) if int(action) == 0 else min(self.n - 1, self._s + 1)
        self._s, self._t = s, self._t + 1
        terminated = s == self.n - 1
        reward = self.goal if terminated else -1.0
        return self._obs(s), reward, terminated, self._t >= self.max_steps, {"state": s}

    def optimal_advantages(self) -> NDArray[np.float64]:
        """``(S, A)`` exact A* at γ = 1 (0 on the terminal cell)."""
        adv = np.zeros((self.n, 2))
        adv[:, 0] = -2.0  # left: one step back, one more step forward
        adv[0, 0] = -1.0  # at the wall, "left" wastes one step
        adv[self.n - 1] = 0.0
        return adv


class Grid(gym.Env[NDArray[np.float32], int]):
    """A small grid from a layout (``.`` free, ``G`` goal +10, ``X`` trap −10, both terminal); 4 moves
    (up, down, left, right), −1 per step, bumping a wall stays put. Observation ``(row, col)`` scaled to
    [0, 1]; ``info["state"]`` the cell index. Exposes its exact arrays (:meth:`evaluator`,
    :meth:`optimal_advantages`) so learned policies can be evaluated exactly.
    """

    MOVES = ((-1, 0), (1, 0), (0, -1), (0, 1))

    def __init__(
        self, layout: tuple[str, ...] = ("....", ".X..", "...X", "X..G"), max_steps: int = 40
    ) -> None:
        self.layout, self.max_steps = layout, max_steps
        self.h, self.w = len(layout), len(layout[0])
        self.n = self.h * self.w
        self.observation_space = gym.spaces.Box(0.0, 1.0, (2,), np.float32)
        self.action_space = gym.spaces.Discrete(4)
        self.terminal = np.array([layout[s // self.w][s % self.w] in "GX" for s in range(self.n)])
        p = np.zeros((self.n, 4, self.n))
        r = np.zeros((self.n, 4))
        for s in range(self.n):
            for a in range(4):
                s2 = self._move(s, a)
                p[s, a, s2] = 1.0
                cell = layout[s2 // self.w][s2 % self.w]
                r[s, a] = 10.0 if cell == "G" else -10.0 if cell == "X" else -1.0
        p[self.terminal] = 0.0
        p[self.terminal, :, np.flatnonzero(self.terminal)[:, None]] = 0.0
        for s in np.flatnonzero(self.terminal):
            p[s, :, s] = 1.0
        r[self.terminal] = 0.0
        self.transition, self.rewards = p, r
        self.starts = np.flatnonzero(~self.terminal)
        self._s, self._t = 0, 0

    def _move(self, s: int, a: int) -> int:
        row, col = divmod(s, self.w)
        dr, dc = self.MOVES[a]
        r2, c2 = min(max(row + dr, 0), self.h - 1), min(max(col + dc, 0), self.w - 1)
        return r2 * self.w + c2

    def state_observations(self, states: NDArray[np.integer] | None = None) -> NDArray[Any]:
        idx = np.arange(self.n) if states is None else np.asarray(states)
        rows, cols = np.divmod(idx, self.w)
        return np.stack([rows / (self.h - 1), cols / (self.w - 1)], axis=-1).astype(np.float32)

    def start_state_options(self, state: int) -> dict[str, Any]:
        return {"start_state": int(state)}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        super().reset(seed=seed)
        if options and "start_state" in options:
            self._s = int(options["start_state"])
        else:
            self._s = int(self.np_random.choice(self.starts))
        self._t = 0
        return self.state_observations(np.array([self._s]))[0], {"state": self._s}

    def step(self, action: int) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        s = self._s
        s2 = self._move(s, int(action))
        self._s, self._t = s2, self._t + 1
        reward = float(self.rewards[s, int(action)])
        obs = self.state_observations(np.array([s2]))[0]
        return obs, reward, bool(self.terminal[s2]), self._t >= self.max_steps, {"state": s2}

    def evaluator(self) -> Any:
        from rlhf.evaluation import PolicyEvaluator

        d0 = (~self.terminal).astype(np.float64) / (~self.terminal).sum()
        return PolicyEvaluator(self.transition, self.rewards, self.terminal, d0, gamma=1.0)

    def optimal_advantages(self, gamma: float = 1.0) -> NDArray[np.float64]:
        from rlhf.planning import value_iteration

        vi = value_iteration(self.transition, self.rewards, self.terminal, gamma)
        return np.asarray(vi.advantages)
