"""Exact tabular planning and evaluation (thesis §5, SPEC §5).

Pure functions, arrays in and frozen results out, vectorised over ``(S, A, S)`` arrays:

* :func:`value_iteration` — Q*, V*, A* for γ ≤ 1 with terminal states; :func:`policy_iteration` and
  :func:`optimal_q_values` — exact Q* for γ < 1;
* :func:`greedy_policy` — **the** meaning of "greedy" in ``rlhf``: uniform over the actions within
  :data:`GREEDY_TIE_TOL` of the maximum (:func:`max_entropy_optimal_policy` is the thesis' name for it
  applied to Q*, §5); :func:`argmax_policy` is the deterministic first-index argmax;
* :func:`policy_evaluation` — exact, by one linear solve; :func:`solve_policy_systems` is the one
  linear-solve core (policy evaluation, policy iteration and the successor features all call it);
* :func:`expected_return`, :func:`uniform_random_policy`, :func:`scaled_return`
  (:class:`rlhf.evaluation.PolicyEvaluator` caches J(π*) and J(uniform) for repeated scoring).

Transition matrices may be dense ``(S, A, S)`` arrays or ``scipy.sparse`` matrices of shape
``(S·A, S)`` (row ``s·A + a``), which is what makes 10,000-state boards fast.

Terminal states are absorbing: their value is 0 and their Q-values are 0, whatever the arrays say.

**γ = 1.** Values are then finite only for policies that terminate with probability 1.
:func:`policy_evaluation` raises :class:`NonTerminatingPolicyError` (a ``ValueError``) when a policy
never terminates from a state that D0 (or the ``states`` you ask about) can start in, instead of
returning a silently wrong number. :func:`value_iteration` stops as soon as it can prove V* = +∞
somewhere (a reachable loop that pays reward) and says so with ``converged=False, diverged=True``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from rlhf.arrays import (
    Transition,
    as_transition,
    check_gamma,
    check_policy,
    check_reward,
    check_terminal_mask,
    check_vector,
)
from rlhf.chains import FIRST_DIVERGENCE_CHECK, DivergenceWatch, improper_states, policy_transition
from rlhf.policy_solver import NonTerminatingPolicyError as NonTerminatingPolicyError
from rlhf.policy_solver import PolicySolver, policy_solver
from rlhf.types import PolicyTable

DEFAULT_GAMMA = 0.999
"""Evaluation discount of the reference code (REFERENCE A5)."""

GREEDY_TIE_TOL = 1e-6
"""Actions whose value is within this of the maximum count as tied in :func:`greedy_policy`."""


# --------------------------------------------------------------------------- kernels


def expected_next(transition: Transition, values: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(S, A)`` (or ``(S, A, ...)`` for ``values (S, ...)``): ``Σ_s' P(s'|s,a) values[s']``."""
    if sp.issparse(transition):
        s_count = transition.shape[1]
        out = transition @ values.reshape(s_count, -1)
        return np.asarray(out).reshape((s_count, transition.shape[0] // s_count, *values.shape[1:]))
    return np.tensordot(transition, values, axes=([2], [0]))


def q_values(
    transition: Transition,
    reward_matrix: NDArray[np.float64],
    values: NDArray[np.float64],
    gamma: float = DEFAULT_GAMMA,
    terminal_mask: NDArray[np.bool_] | None = None,
) -> NDArray[np.float64]:
    """``Q(s, a) = R(s, a) + γ Σ_s' P(s'|s,a) V(s')`` ``(S, A)``; zero on terminal states."""
    q = np.asarray(reward_matrix, dtype=np.float64) + gamma * expected_next(transition, np.asarray(values))
    if terminal_mask is not None:
        q[np.asarray(terminal_mask, dtype=bool)] = 0.0
    return q


def advantages(q: NDArray[np.float64], values: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
    """``A(s, a) = Q(s, a) − V(s)`` ``(S, A)``; with ``values=None``, ``V = max_a Q`` (so A* has max 0)."""
    v = q.max(axis=1) if values is None else np.asarray(values)
    return q - v[:, None]


def solve_policy_systems(
    transition: Transition,
    policies: NDArray[np.float64],
    rhs: NDArray[np.float64],
    terminal_mask: NDArray[np.bool_],
    gamma: float,
) -> NDArray[np.float64]:
    """Solve ``(I − γ P_π) X_π = b_π`` for every policy π, with ``X = 0`` on terminal states.

    The one linear-solve entry point of ``rlhf``: policy evaluation (``b = R_π``), policy iteration,
    successor features (``b = Σ_a π φ̄``) and successor representations (``b = I``) all call it. The
    work is done by the MDP's cached :class:`~rlhf.policy_solver.PolicySolver` (sparse structure built
    once; dense batched solves for small systems, reused sparse LU factorisations for large ones).

    Args:
        transition: validated ``(S, A, S)`` dense or ``(S·A, S)`` CSR (:func:`rlhf.arrays.as_transition`).
        policies: ``(P, S, A)``.
        rhs: ``(P, S, ...)`` right-hand sides.
        terminal_mask: ``(S,)``.
        gamma: discount.

    Returns:
        ``(P, S, ...)``.

    Raises:
        NonTerminatingPolicyError: if a system is singular (γ = 1 and a policy that never ends).
    """
    return policy_solver(transition, terminal_mask, gamma).solve(policies, rhs)


def _policy_values(
    p: Transition, r: NDArray[np.float64], pi: NDArray[np.float64], term: NDArray[np.bool_], gamma: float
) -> NDArray[np.float64]:
    """``V^π (S,)`` of one policy on validated arrays (``R_π = Σ_a π r``)."""
    values: NDArray[np.float64] = solve_policy_systems(p, pi[None], (pi * r).sum(axis=1)[None], term, gamma)[
        0
    ]
    return values


# --------------------------------------------------------------------------- value iteration


@dataclass(frozen=True)
class ValueIterationResult:
    """Result of :func:`value_iteration`; arrays are read-only."""

    q_values: NDArray[np.float64]
    """``(S, A)``: Q*."""
    values: NDArray[np.float64]
    """``(S,)``: V* = max_a Q*."""
    converged: bool
    """Whether the values are optimal: the Bellman residual fell below ``tol`` within ``max_iter``
    sweeps, or (γ < 1, ``exact=True``) policy iteration reached its fixed point."""
    n_iter: int
    """Value-iteration sweeps done (policy-iteration solves not counted)."""
    residual: float
    """Final max-norm Bellman residual ``‖T V − V‖∞`` (after policy iteration: the largest improvement
    any action offers, ``max_a Q(s, a) − V(s)``)."""
    gamma: float
    diverged: bool = False
    """γ = 1 only: value iteration stopped early because V* = +∞ is proven somewhere (a reachable loop
    with positive reward). ``converged`` is then False and the arrays hold the last sweep's
    (meaningless) values. (States that can never terminate and lose reward on every loop have
    V* = −∞; they are not flagged: value iteration keeps sweeping, so the other states' values still
    converge, and ``converged`` ends False, as for any sweep cap.)"""

    @property
    def advantages(self) -> NDArray[np.float64]:
        """``(S, A)``: A* = Q* − V* (max over actions is 0 in every state)."""
        return advantages(self.q_values, self.values)


def _max_over_actions(q: NDArray[np.float64]) -> NDArray[np.float64]:
    """``max_a q[s, a]`` ``(S,)``. Reducing the contiguous transpose is ~15× faster than
    ``q.max(axis=1)`` for few actions (numpy reduces short inner axes slowly)."""
    out: NDArray[np.float64] = np.ascontiguousarray(q.T).max(axis=0)
    return out


def _argmax_actions(q: NDArray[np.float64]) -> NDArray[np.int64]:
    """``argmax_a q[s, a]`` ``(S,)``, first index on ties (as ``np.argmax(q, axis=1)``)."""
    out: NDArray[np.int64] = np.ascontiguousarray(q.T).argmax(axis=0)
    return out


#: Sweeps after which value iteration first tries to finish exactly (γ < 1) or to prove divergence
#: (γ = 1), then every doubling.
_FIRST_CHECK = FIRST_DIVERGENCE_CHECK

#: Policy-iteration rounds after value iteration, and when tried early on a stable greedy policy.
_PI_ROUNDS = 100
_EARLY_PI_ROUNDS = 10


@dataclass(frozen=True)
class PolicyIterationResult:
    """Result of :func:`warm_policy_iteration`."""

    q_values: NDArray[np.float64]
    """``(S, A)``: Q of the final policy (Q* if ``converged``)."""
    actions: NDArray[np.int64]
    """``(S,)``: the final deterministic policy."""
    converged: bool
    """Whether no action improves on the policy any more (then ``q_values`` is Q* to round-off)."""
    residual: float
    """``max_s (max_a Q(s, a) − V^π(s))``."""


def warm_policy_iteration(
    transition: Transition,
    reward_matrix: NDArray[np.float64],
    terminal_mask: NDArray[np.bool_],
    gamma: float,
    actions: NDArray[np.int64],
    max_iter: int,
    solver: PolicySolver | None = None,
) -> PolicyIterationResult:
    """Policy iteration (γ < 1) from the deterministic policy ``actions (S,)``, on validated arrays.

    No argument checks (see :func:`policy_iteration` for the checked entry point): this is the fast path
    of a learner that re-plans at every optimisation step, warm-started from the last step's policy.
    One exact linear solve per round; an action is replaced only where another improves on it by more
    than ``1e-12 · max|Q|``, so ties never make it cycle. ``solver``: the MDP's
    :class:`~rlhf.policy_solver.PolicySolver` for ``(transition, terminal_mask, gamma)`` (default: the
    cached one).
    """
    s_count = reward_matrix.shape[0]
    solve = policy_solver(transition, terminal_mask, gamma) if solver is None else solver
    r = np.array(reward_matrix, dtype=np.float64)
    r[terminal_mask] = 0.0
    states = np.arange(s_count)
    acts = np.array(actions, dtype=np.int64)
    q = r
    residual = np.inf
    for _ in range(max_iter):
        v = solve.evaluate_actions(acts, r)
        q = r + gamma * solve.expected_next(v)
        q[terminal_mask] = 0.0
        best = _argmax_actions(q)
        gain = q[states, best] - q[states, acts]
        residual = float(gain.max())
        improve = gain > 1e-12 * max(1.0, float(np.max(np.abs(q))))
        if not improve.any():
            return PolicyIterationResult(q, acts, True, residual)
        acts = np.where(improve, best, acts)
    return PolicyIterationResult(q, acts, False, residual)


def warm_policy_iterations(
    solver: PolicySolver,
    rewards: NDArray[np.float64],
    actions: NDArray[np.int64],
    max_iter: int,
) -> list[PolicyIterationResult]:
    """:func:`warm_policy_iteration` for ``B`` reward tables ``rewards (B, S, A)`` at once, from
    ``actions (B, S)``, on the solver's MDP (its terminal mask and γ).

    Each table goes through exactly the rounds it would alone, and gets the same result to the last bit:
    only the work is shared — the still-improving tables' policies are evaluated in one batched solve
    (:meth:`~rlhf.policy_solver.PolicySolver.evaluate_many`) and their next values in one sparse
    product, which is what makes planning many random rewards (a policy set Π) cheap.
    """
    term, gamma = solver.terminal_mask, solver.gamma
    r = np.array(rewards, dtype=np.float64)
    r[:, term] = 0.0
    acts = np.array(actions, dtype=np.int64)
    q = r.copy()
    residual = np.full(r.shape[0], np.inf)
    done = np.zeros(r.shape[0], dtype=bool)
    active = np.arange(r.shape[0])
    for _ in range(max_iter):
        if active.size == 0:
            break
        v = solver.evaluate_many(acts[active], r[active])  # (b, S)
        qa = r[active] + gamma * np.moveaxis(solver.expected_next(np.ascontiguousarray(v.T)), 2, 0)
        qa[:, term] = 0.0
        q[active] = qa
        best = np.ascontiguousarray(np.moveaxis(qa, 2, 0)).argmax(axis=0)  # (b, S), first index on ties
        now = acts[active]
        rows = qa.reshape(-1, qa.shape[2])
        flat = np.arange(rows.shape[0])
        gain = (rows[flat, best.reshape(-1)] - rows[flat, now.reshape(-1)]).reshape(now.shape)
        residual[active] = gain.max(axis=1)
        scale = np.maximum(1.0, np.abs(qa).max(axis=(1, 2)))
        improve = gain > 1e-12 * scale[:, None]
        stable = ~improve.any(axis=1)
        done[active[stable]] = True
        acts[active] = np.where(improve, best, now)
        active = active[~stable]
    return [
        PolicyIterationResult(q[i], acts[i].copy(), bool(done[i]), float(residual[i]))
        for i in range(r.shape[0])
    ]


def policy_iteration(
    transition_matrix: Transition,
    reward_matrix: NDArray[np.float64],
    terminal_mask: NDArray[np.bool_] | None = None,
    gamma: float = DEFAULT_GAMMA,
    init_actions: NDArray[np.int64] | None = None,
    max_iter: int = 1000,
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Exact ``Q* (S, A)`` and a greedy optimal action per state by policy iteration (γ < 1).

    Each round is one exact linear solve; warm-started from ``init_actions`` (e.g. the previous
    optimisation step's optimal policy) it usually needs one or two. Unlike value iteration it does
    not slow down when optimal policies loop (γ = 0.999: values ~ 1/(1 − γ), REFERENCE pitfall 5).

    Args:
        transition_matrix: ``(S, A, S)`` dense or ``(S·A, S)`` sparse.
        reward_matrix: ``(S, A)`` expected reward.
        terminal_mask: ``(S,)``.
        gamma: discount in ``[0, 1)``.
        init_actions: ``(S,)`` initial deterministic policy (default: greedy in the immediate reward).
        max_iter: cap on the number of rounds.

    Returns:
        ``(q, actions)``: Q* and the actions of the final (optimal) policy.

    Raises:
        ValueError: for γ = 1 (use :func:`value_iteration`), bad shapes, or no convergence in
            ``max_iter`` rounds.
    """
    gamma = check_gamma(gamma)
    if gamma >= 1.0:
        raise ValueError("policy_iteration: needs gamma < 1; use rlhf.planning.value_iteration at gamma = 1")
    p, s_count, a_count = as_transition(transition_matrix)
    r = check_reward(reward_matrix, s_count, a_count)
    term = check_terminal_mask(terminal_mask, s_count)
    if init_actions is None:
        acts = _argmax_actions(r)
    else:
        acts = np.asarray(init_actions, dtype=np.int64)
        if acts.shape != (s_count,) or acts.min() < 0 or acts.max() >= a_count:
            raise ValueError(
                f"init_actions: expected ({s_count},) actions in [0, {a_count}), got shape {acts.shape}"
            )
    res = warm_policy_iteration(p, r, term, gamma, acts, max_iter)
    if not res.converged:
        raise ValueError(f"policy_iteration: no fixed point within max_iter = {max_iter} rounds")
    return res.q_values, res.actions


def optimal_q_values(
    transition_matrix: Transition,
    reward_matrix: NDArray[np.float64],
    terminal_mask: NDArray[np.bool_] | None = None,
    gamma: float = DEFAULT_GAMMA,
) -> NDArray[np.float64]:
    """Exact ``Q* (S, A)``: policy iteration for γ < 1, value iteration at γ = 1."""
    if gamma < 1.0:
        return policy_iteration(transition_matrix, reward_matrix, terminal_mask, gamma)[0]
    return np.asarray(value_iteration(transition_matrix, reward_matrix, terminal_mask, gamma).q_values)


class _EarlyExactFinish:
    """γ < 1: once value iteration's greedy policy is the same at two checkpoints (64, 128, 256, …
    sweeps), a few policy-iteration solves finish the job exactly (slow geometric convergence of
    looping policies and learned rewards)."""

    def __init__(self, p: Transition, r: NDArray[np.float64], term: NDArray[np.bool_], gamma: float) -> None:
        self.p, self.r, self.term, self.gamma = p, r, term, gamma
        self.check_at = _FIRST_CHECK
        self.last_greedy: NDArray[np.int64] | None = None

    def finish(self, n: int, q: NDArray[np.float64]) -> PolicyIterationResult | None:
        if n != self.check_at:
            return None
        self.check_at *= 2
        greedy = _argmax_actions(q)
        done = None
        if self.last_greedy is not None and np.array_equal(greedy, self.last_greedy):
            res = warm_policy_iteration(self.p, self.r, self.term, self.gamma, greedy, _EARLY_PI_ROUNDS)
            done = res if res.converged else None
        self.last_greedy = greedy
        return done


@dataclass
class _Sweeps:
    """State of value iteration's sweeps."""

    v: NDArray[np.float64]
    q: NDArray[np.float64]
    n: int = 0
    residual: float = np.inf
    converged: bool = False
    diverged: bool = False
    finished: bool = False


def _sweep(
    p: Transition,
    r: NDArray[np.float64],
    term: NDArray[np.bool_],
    gamma: float,
    tol: float,
    max_iter: int,
    exact: bool,
) -> _Sweeps:
    """Synchronous Bellman sweeps until ``tol``, the cap, a proof of divergence (γ = 1) or an exact
    finish (γ < 1, ``exact``)."""
    state = _Sweeps(np.zeros(term.shape[0]), r)
    term_idx = np.flatnonzero(term)
    undiscounted = gamma == 1.0
    early = _EarlyExactFinish(p, r, term, gamma) if exact and not undiscounted else None
    watch = DivergenceWatch(p, r, term) if undiscounted else None
    for n in range(1, max_iter + 1):
        q = r + gamma * expected_next(p, state.v)
        q[term_idx] = 0.0
        v_new = _max_over_actions(q)
        delta = v_new - state.v
        state.n, state.q, state.v, state.residual = n, q, v_new, float(np.max(np.abs(delta)))
        if not np.isfinite(state.residual):
            state.diverged = undiscounted
            break
        if state.residual < tol:
            state.converged = True
            break
        done = early.finish(n, q) if early is not None else None
        if done is not None:
            state.v, state.q, state.residual = _max_over_actions(done.q_values), done.q_values, done.residual
            state.converged = state.finished = True
            break
        if watch is not None and watch.diverged(n, state.v, q, delta):
            state.diverged = True
            break
    return state


def value_iteration(
    transition_matrix: Transition,
    reward_matrix: NDArray[np.float64],
    terminal_mask: NDArray[np.bool_] | None = None,
    gamma: float = DEFAULT_GAMMA,
    tol: float = 1e-10,
    max_iter: int = 100_000,
    exact: bool = True,
) -> ValueIterationResult:
    """Optimal values by synchronous value iteration, optionally finished exactly.

    Args:
        transition_matrix: ``(S, A, S)`` dense or ``(S·A, S)`` sparse ``P(s'|s,a)``.
        reward_matrix: ``(S, A)`` expected reward ``R(s, a)``.
        terminal_mask: ``(S,)`` absorbing states (value 0).
        gamma: discount in ``[0, 1]``.
        tol: stop when ``‖T V − V‖∞ < tol``.
        max_iter: cap on the number of sweeps.
        exact: for γ < 1, finish with policy-iteration steps (one linear solve each) from the greedy
            policy, so the values are exact to machine precision even where value iteration converges
            slowly (looping optimal policies, learned rewards; REFERENCE pitfall 5). ``converged`` then
            reports whether policy iteration reached its fixed point. The switch happens early — after
            64, 128, 256, … sweeps, as soon as the greedy policy is the same at two such checkpoints
            and a few solves reach the fixed point — instead of sweeping down to ``tol`` first.

    Returns:
        A :class:`ValueIterationResult`; ``converged`` is False if the cap was hit (never silently).

    At γ = 1 the optimal values are +∞ when the agent can collect reward forever (e.g. a learned reward
    that pays for a loop between two coins). Value iteration would then sweep ``max_iter`` times;
    instead it stops as soon as this is proven — on deterministic MDPs when some ``V_n`` exceeds
    ``S · max(R, 0)`` (no state without a paying loop gets there: a walk is a simple path plus
    cycles), and on any MDP by the checks of :class:`rlhf.chains.DivergenceWatch` after 64, 128, 256, … sweeps —
    and returns ``converged=False`` with ``diverged=True``.
    """
    gamma = check_gamma(gamma)
    p, s_count, a_count = as_transition(transition_matrix)
    r = check_reward(reward_matrix, s_count, a_count).copy()
    term = check_terminal_mask(terminal_mask, s_count)
    if max_iter < 1:
        raise ValueError(f"max_iter: expected at least 1, got {max_iter}")
    r[term] = 0.0
    state = _sweep(p, r, term, gamma, tol, max_iter, exact)
    v, converged, residual = state.v, state.converged, state.residual
    if exact and gamma < 1.0 and np.isfinite(residual) and not state.finished:
        res = warm_policy_iteration(p, r, term, gamma, _argmax_actions(state.q), _PI_ROUNDS)
        v, converged, residual = _max_over_actions(res.q_values), res.converged, res.residual
    q = r + gamma * expected_next(p, v)
    q[term] = 0.0
    v = q.max(axis=1)
    q.flags.writeable = False
    v.flags.writeable = False
    return ValueIterationResult(q, v, converged, state.n, residual, gamma, state.diverged)


# --------------------------------------------------------------------------- policies


def greedy_policy(q: NDArray[np.float64], tol: float = GREEDY_TIE_TOL) -> NDArray[np.float64]:
    """``(S, A)``: uniform over the actions within ``tol`` of ``max_a q(s, a)`` — what "greedy" means in ``rlhf``.

    For Q* this is the thesis' maximum-entropy optimal policy (§5, :func:`max_entropy_optimal_policy`);
    for a learned Â* it is greedy Â* (§7). The reference used exact float equality (REFERENCE
    pitfall 6); a small tolerance makes the policy robust to round-off between equal-valued paths.
    """
    q = np.asarray(q, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] == 0:
        raise ValueError(f"q: expected shape (S, A) with A >= 1, got {q.shape}")
    if np.isnan(q).any():
        raise ValueError(f"q: contains NaN (first at state {int(np.argwhere(np.isnan(q))[0, 0])})")
    if not (np.isfinite(tol) and tol >= 0):
        raise ValueError(f"tol: expected a finite tolerance >= 0, got {tol}")
    best = q >= q.max(axis=1, keepdims=True) - tol
    out: NDArray[np.float64] = best / best.sum(axis=1, keepdims=True)
    return out


def max_entropy_optimal_policy(q: NDArray[np.float64], tol: float = GREEDY_TIE_TOL) -> NDArray[np.float64]:
    """``(S, A)``: the maximum-entropy optimal policy of ``q = Q*`` (thesis §5) = :func:`greedy_policy`."""
    return greedy_policy(q, tol)


def argmax_policy(q: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(S, A)``: the deterministic one-hot ``argmax_a q(s, a)``, first index on ties (not "greedy":
    ties are not shared)."""
    q = np.asarray(q)
    pi = np.zeros(q.shape)
    pi[np.arange(q.shape[0]), np.argmax(q, axis=1)] = 1.0
    return pi


def uniform_random_policy(n_states: int, n_actions: int) -> NDArray[np.float64]:
    """``(S, A)``: every action with probability ``1 / A``."""
    return np.full((n_states, n_actions), 1.0 / n_actions)


def policy_array(policy: NDArray[np.float64] | PolicyTable) -> NDArray[np.float64]:
    """The ``(S, A)`` action probabilities of a table or of a policy object with ``.probabilities``."""
    if isinstance(policy, PolicyTable) and not isinstance(policy, np.ndarray):
        return np.asarray(policy.probabilities, dtype=np.float64)
    return np.asarray(policy, dtype=np.float64)


# --------------------------------------------------------------------------- policy evaluation


def policy_evaluation(
    transition_matrix: Transition,
    reward_matrix: NDArray[np.float64],
    policy: NDArray[np.float64] | PolicyTable,
    terminal_mask: NDArray[np.bool_] | None = None,
    gamma: float = DEFAULT_GAMMA,
    states: NDArray[np.bool_] | None = None,
) -> NDArray[np.float64]:
    """Exact ``V^π (S,)`` by one linear solve of ``(I − γ P_π) V = R_π``.

    Args:
        transition_matrix: ``(S, A, S)`` dense or ``(S·A, S)`` sparse.
        reward_matrix: ``(S, A)``.
        policy: ``(S, A)`` action probabilities, or a policy object with ``.probabilities``.
        terminal_mask: ``(S,)`` absorbing states (value 0).
        gamma: discount in ``[0, 1]``.
        states: ``(S,)`` the states whose values must be finite at γ = 1 (default: all non-terminal).

    Raises:
        NonTerminatingPolicyError: at γ = 1, if the policy fails to terminate with probability 1 from
            one of ``states``. Other states without a finite value are returned as ``nan``.
    """
    gamma = check_gamma(gamma)
    p, s_count, a_count = as_transition(transition_matrix)
    r = check_reward(reward_matrix, s_count, a_count).copy()
    pi = check_policy(policy_array(policy), s_count, a_count)
    term = check_terminal_mask(terminal_mask, s_count)
    r[term] = 0.0
    if gamma < 1.0:
        return _policy_values(p, r, pi, term, gamma)
    improper = improper_states(policy_transition(p, pi), term)
    asked = ~term if states is None else check_vector("states", states, s_count, dtype=bool)
    if (improper & asked).any():
        s = int(np.flatnonzero(improper & asked)[0])
        raise NonTerminatingPolicyError(
            f"policy never terminates (with probability 1) from state {s} at gamma = 1, so its value is "
            f"undefined; evaluate with gamma < 1 (e.g. {DEFAULT_GAMMA})"
        )
    v = np.full(s_count, np.nan)
    proper = ~improper
    vals = _policy_values(p, r, pi, term | improper, 1.0)
    v[proper] = vals[proper]
    return v


def expected_return(values: NDArray[np.float64], initial_state_dist: NDArray[np.float64]) -> float:
    """``J = Σ_s D0(s) V(s)``: the average return over start states."""
    d0 = np.asarray(initial_state_dist, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    if d0.shape != v.shape:
        raise ValueError(f"initial_state_dist: expected shape {v.shape}, got {d0.shape}")
    if (d0 < 0).any() or abs(d0.sum() - 1.0) > 1e-8:
        raise ValueError(f"initial_state_dist: expected probabilities summing to 1, got sum {d0.sum():.6g}")
    mask = d0 > 0
    return float(d0[mask] @ v[mask])


def scaled_return(policy_return: float, optimal_return: float, random_return: float) -> float:
    """Scaled return ``(J(π) − J(uniform)) / (J(π*) − J(uniform))`` (SPEC §5).

    1 = optimal, 0 = uniform random, < 0 worse than random (unbounded below).
    """
    denom = optimal_return - random_return
    if not denom > 0:
        raise ValueError(
            f"scaled return undefined: optimal return {optimal_return} does not exceed the uniform random "
            f"policy's {random_return}"
        )
    return (policy_return - random_return) / denom
