"""Tabular Q-learning of Fig. 10 on an MDP's arrays, under either protocol's settings.

:func:`q_learning_curve` runs Q-learning (Q₀ = 0, step size α, discount γ, ε-greedy with ε multiplied
by ``eps_decay`` after every environment step) on the dynamics of a tabular MDP with a given
``(S, A)`` reward table (the true r, A*_r or a learned Â*_r), and scores the greedy policy under the
**true** reward at fixed points of the budget, giving a scaled-return learning curve; :func:`aac` is
the area above that curve. The settings (:class:`~rlhf.experiments.protocols.QLearningSettings`)
switch between the authors' details (first-index argmax, 1601 episodes evaluated after episodes
0, 20, …, 1600, evaluation uniform over *exactly* equal maxima) and ours (random tie-breaking, a
budget of environment steps, a 1e−6 tie tolerance), which is what the ablation of Fig. 10 needs.

The loop is a plain Python loop over environment steps (Q-learning is sequential), with every random
number drawn in blocks from one ``numpy.random.Generator``: same seed, same curve.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from rlhf.arrays import as_transition
from rlhf.experiments.protocols import QLearningSettings

__all__ = ["QLearningCurve", "aac", "greedy_table_policy", "q_learning_curve"]


@dataclass(frozen=True)
class QLearningCurve:
    """A learning curve: scaled return of the greedy policy at each evaluation point."""

    x: NDArray[np.float64]
    """Evaluation points in the budget's unit (episodes or environment steps)."""
    scaled_returns: NDArray[np.float64]
    n_steps: int
    n_episodes: int
    q_table: NDArray[np.float64]

    def aac(self) -> float:
        return aac(self.x, self.scaled_returns)


def aac(x: NDArray[np.float64], y: NDArray[np.float64]) -> float:
    """Area above the curve clipped to ``[−1, 1]`` and below 1, per unit of ``x`` (trapezoid).

    0 = optimal from the first point on, 1 = uniform random throughout, 2 = at or below −1.
    """
    xs, ys = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if xs.ndim != 1 or xs.shape != ys.shape or xs.size < 2 or not np.all(np.diff(xs) > 0):
        raise ValueError(f"aac: expected increasing x and y of equal length >= 2, got {xs.shape}, {ys.shape}")
    gap = 1.0 - np.clip(ys, -1.0, 1.0)
    area = float(np.sum((gap[1:] + gap[:-1]) * np.diff(xs)) / 2.0)
    return area / float(xs[-1] - xs[0])


def greedy_table_policy(q: NDArray[np.float64], tie_tol: float) -> NDArray[np.float64]:
    """``(S, A)``: uniform over the actions within ``tie_tol`` of ``max_a q`` (0: exactly equal)."""
    best = q >= q.max(axis=1, keepdims=True) - tie_tol
    out: NDArray[np.float64] = best / best.sum(axis=1, keepdims=True)
    return out


class _Dynamics:
    """Next-state draws: a lookup table when deterministic, inverse-CDF sampling otherwise."""

    def __init__(self, transition: object) -> None:
        p, s_count, a_count = as_transition(transition)
        raw = sp.csr_matrix(p).toarray() if sp.issparse(p) else np.asarray(p)
        dense = np.asarray(raw, dtype=np.float64).reshape(s_count, a_count, s_count)
        self.deterministic = bool(np.all(dense.max(axis=2) == 1.0))
        self.table: list[list[int]] = dense.argmax(axis=2).tolist()
        self.cdf = np.cumsum(dense, axis=2)
        self.n_states, self.n_actions = s_count, a_count

    def next(self, s: int, a: int, u: float) -> int:
        if self.deterministic:
            return self.table[s][a]
        idx = int(np.searchsorted(self.cdf[s, a], u * self.cdf[s, a, -1], side="right"))
        return min(idx, self.n_states - 1)


class _Uniforms:
    """Uniform draws in blocks (scalar draws from a Generator are slow)."""

    def __init__(self, rng: np.random.Generator, block: int = 8192) -> None:
        self.rng, self.block = rng, block
        self.buf: list[float] = []
        self.i = 0

    def __call__(self) -> float:
        if self.i >= len(self.buf):
            self.buf = self.rng.random(self.block).tolist()
            self.i = 0
        u = self.buf[self.i]
        self.i += 1
        return u


def _choose(row: list[float], tie_break: str, u: _Uniforms) -> int:
    m = max(row)
    if tie_break == "first":
        return row.index(m)
    best = [i for i, v in enumerate(row) if v == m]
    return best[0] if len(best) == 1 else best[min(int(u() * len(best)), len(best) - 1)]


def q_learning_curve(
    transition: object,
    reward: NDArray[np.float64],
    terminal_mask: NDArray[np.bool_],
    start_states: NDArray[np.int64],
    settings: QLearningSettings,
    evaluate: Callable[[NDArray[np.float64]], float],
    seed: int,
) -> QLearningCurve:
    """Q-learn on ``reward`` and score the greedy policy with ``evaluate`` along the way.

    Args:
        transition: ``(S, A, S)`` dense or ``(S·A, S)`` sparse dynamics.
        reward: ``(S, A)`` reward the agent is trained on (rows of terminal states are never used).
        terminal_mask: ``(S,)``; entering a terminal state ends the episode (no bootstrap).
        start_states: the states episodes start in, uniformly (e.g. the support of D0).
        settings: α, γ, ε schedule, tie-breaking, budget, evaluation points and tie tolerance.
        evaluate: ``policy (S, A) -> scaled return`` under the true reward.
        seed: the generator of exploration, tie-breaking, start states and stochastic transitions.

    Returns:
        The curve: with ``budget_unit="episodes"`` evaluated after episodes ``0, e, 2e, …, budget``
        (``budget + 1`` episodes); with ``"steps"`` at steps ``0, e, …, budget``.
    """
    dyn = _Dynamics(transition)
    r = np.asarray(reward, dtype=np.float64)
    if r.shape != (dyn.n_states, dyn.n_actions) or not np.all(np.isfinite(r)):
        raise ValueError(f"reward: expected a finite ({dyn.n_states}, {dyn.n_actions}) table, got {r.shape}")
    term = [bool(t) for t in np.asarray(terminal_mask, dtype=bool)]
    starts = [int(s) for s in np.asarray(start_states).ravel()]
    if not starts or any(term[s] for s in starts):
        raise ValueError("start_states: expected at least one state, none of them terminal")
    run = _Run(dyn, r.tolist(), term, settings, evaluate, _Uniforms(np.random.default_rng(seed)))
    by_steps = settings.budget_unit == "steps"
    if by_steps:
        run.score(0)
    while run.steps < settings.budget if by_steps else run.episodes <= settings.budget:
        run.episode(starts)
        if not by_steps and run.episodes % settings.eval_every == 0:
            run.score(run.episodes)
        run.episodes += 1
    return QLearningCurve(
        x=np.asarray(run.xs),
        scaled_returns=np.asarray(run.ys),
        n_steps=run.steps,
        n_episodes=run.episodes,
        q_table=np.asarray(run.q),
    )


class _Run:
    """The state of one Q-learning run (Q table, ε, counters, the curve so far)."""

    def __init__(
        self,
        dyn: _Dynamics,
        reward: list[list[float]],
        term: list[bool],
        settings: QLearningSettings,
        evaluate: Callable[[NDArray[np.float64]], float],
        u: _Uniforms,
    ) -> None:
        self.dyn, self.reward, self.term, self.st, self.evaluate, self.u = (
            dyn,
            reward,
            term,
            settings,
            evaluate,
            u,
        )
        self.q = [[0.0] * dyn.n_actions for _ in range(dyn.n_states)]
        self.eps = settings.eps0
        self.steps = self.episodes = 0
        self.xs: list[float] = []
        self.ys: list[float] = []

    def score(self, at: int) -> None:
        self.xs.append(float(at))
        self.ys.append(float(self.evaluate(greedy_table_policy(np.asarray(self.q), self.st.eval_tie_tol))))

    def episode(self, starts: list[int]) -> None:
        """One episode from a uniform start: to a terminal state, the step cap, or the step budget."""
        st, dyn, q, u = self.st, self.dyn, self.q, self.u
        by_steps = st.budget_unit == "steps"
        s = starts[min(int(u() * len(starts)), len(starts) - 1)]
        for _ in range(st.max_episode_steps):
            a = _choose(q[s], st.tie_break, u)
            if u() < self.eps:
                a = min(int(u() * dyn.n_actions), dyn.n_actions - 1)
            self.eps *= st.eps_decay
            nxt = dyn.next(s, a, u() if not dyn.deterministic else 0.0)
            target = self.reward[s][a] if self.term[nxt] else self.reward[s][a] + st.gamma * max(q[nxt])
            q[s][a] += st.alpha * (target - q[s][a])
            self.steps += 1
            s = nxt
            if by_steps and self.steps % st.eval_every == 0:
                self.score(self.steps)
            if self.term[nxt] or (by_steps and self.steps >= st.budget):
                return
