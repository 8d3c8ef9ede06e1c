"""Successor features and the policy set Π of the regret learner (thesis Algorithm 1, Eq. 7; SPEC §3).

For a policy π and transition features φ(s, a, s') with expectation ``φ̄(s, a) = E[φ(s, a, s')]``,

* ``ψ_V^π(s) = Σ_a π(a|s) [φ̄(s, a) + γ Σ_s' P(s'|s, a) ψ_V^π(s')]`` and
* ``ψ_Q^π(s, a) = φ̄(s, a) + γ Σ_s' P(s'|s, a) ψ_V^π(s')``,

with ``ψ = 0`` on terminal (absorbing) states, so that ``V^π = ψ_V^π · w`` and ``Q^π = ψ_Q^π · w`` for
every linear reward ``r = φᵀw``. They are computed **exactly**, by one linear solve
``(I − γ P_π) ψ_V = Σ_a π φ̄`` per policy (batched over policies), not by iterative sweeps.

The features of the transition that *enters* a terminal state are counted (they are part of
``φ̄(s, a)``); the reference code dropped them, so its ``w·ψ`` was ``V^π`` minus the terminal reward
(REFERENCE A4, pitfall 2). Only transitions *from* terminal states have zero features.

:func:`generate_policy_set` builds Π as in the reference (REFERENCE A4): random reward weights drawn
per feature from a small set, their maximum-entropy optimal policies, de-duplicated, **without** the
maximum-entropy optimal policy of the true reward.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from rlhf.arrays import (
    Transition,
    as_transition,
    check_features,
    check_gamma,
    check_policies,
    check_terminal_mask,
    readonly,
)
from rlhf.chains import improper_states, policy_transition
from rlhf.persistence import atomic_folder, read_arrays, read_config, write_folder
from rlhf.planning import (
    DEFAULT_GAMMA,
    GREEDY_TIE_TOL,
    NonTerminatingPolicyError,
    max_entropy_optimal_policy,
    warm_policy_iteration,
    warm_policy_iterations,
)
from rlhf.policy_solver import PolicySolver, policy_solver

__all__ = [
    "REFERENCE_WEIGHT_VALUES",
    "PolicySet",
    "generate_policy_set",
    "policy_value_operators",
    "successor_features",
]

#: Per-feature weight values of the reference's policy generator (REFERENCE A4).
REFERENCE_WEIGHT_VALUES: tuple[float, ...] = (50.0, -50.0, 1.0, -1.0, -2.0, 0.0, -10.0, 10.0, 5.0)

POLICY_SET_FORMAT_VERSION = 2

_PLAN_BATCH = 32
"""Most random rewards planned together by :func:`generate_policy_set` (one batched policy iteration)."""
_PLAN_ENTRIES = 1 << 13
"""... and at most about this many (policy, state) entries per batch: batching pays for the per-call
overhead of small MDPs; on large ones the arrays are big already, and a batch only adds draws planned
ahead for nothing (at most the policies still missing are drawn ahead)."""


def check_proper(p: Transition, pi: NDArray[np.float64], term: NDArray[np.bool_]) -> None:
    """At γ = 1 the solve is singular unless every policy of ``pi (P, S, A)`` terminates from every
    non-terminal state; raise :class:`~rlhf.planning.NonTerminatingPolicyError` otherwise."""
    for i in range(pi.shape[0]):
        improper = improper_states(policy_transition(p, pi[i]), term)
        if improper.any():
            raise NonTerminatingPolicyError(
                f"policy {i} never terminates (with probability 1) from state {int(np.flatnonzero(improper)[0])} "
                "at gamma = 1, so its successor features are infinite; use gamma < 1 (e.g. 0.999)"
            )


def successor_features(
    transition: Transition,
    expected_features: NDArray[np.float64],
    policy: NDArray[np.float64],
    terminal_mask: NDArray[np.bool_] | None = None,
    gamma: float = DEFAULT_GAMMA,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Exact successor features ψ_V^π and ψ_Q^π (SPEC §3; thesis Algorithm 1).

    Counts the features of the transition that enters a terminal state; ψ = 0 on terminal states.

    Args:
        transition: ``(S, A, S)`` dense or ``(S·A, S)`` sparse ``P(s'|s, a)``.
        expected_features: ``(S, A, K)``: ``φ̄(s, a) = Σ_s' P(s'|s, a) φ(s, a, s')``. Rows of terminal
            states are ignored (absorbing transitions have zero features).
        policy: ``(S, A)`` or ``(P, S, A)`` action probabilities (batched over policies).
        terminal_mask: ``(S,)`` absorbing states.
        gamma: discount in ``[0, 1]``; at γ = 1 every policy must terminate with probability 1.

    Returns:
        ``(psi_v, psi_q)`` of shapes ``(S, K)`` and ``(S, A, K)``, or ``(P, S, K)`` and ``(P, S, A, K)``
        for batched policies, such that ``ψ_V^π · w = V^π`` and ``ψ_Q^π · w = Q^π`` for ``r̄ = φ̄ w``.

    Raises:
        NonTerminatingPolicyError: at γ = 1, for a policy that does not terminate.
    """
    gamma = check_gamma(gamma)
    p, s_count, a_count = as_transition(transition)
    phi = check_features(expected_features, s_count, a_count).copy()
    pi, single = check_policies(policy, s_count, a_count)
    term = check_terminal_mask(terminal_mask, s_count)
    phi[term] = 0.0
    if gamma == 1.0:
        check_proper(p, pi, term)
    solver = policy_solver(p, term, gamma)
    rhs = np.einsum("psa,sak->psk", pi, phi)
    psi_v = solver.solve(pi, rhs)
    psi_q = phi[None] + gamma * next_values(solver, psi_v)
    psi_q[:, term] = 0.0
    if single:
        return psi_v[0], psi_q[0]
    return psi_v, psi_q


def next_values(solver: PolicySolver, x: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(P, S, A, ...)``: ``Σ_s' P(s'|s, a) x_π(s')`` for every policy's ``x (P, S, ...)``, in one
    sparse product."""
    n_pol, s_count, tail = x.shape[0], x.shape[1], x.shape[2:]
    moved = np.moveaxis(x, 0, 1).reshape(s_count, -1)  # (S, P·…)
    nxt = solver.expected_next(moved).reshape(s_count, solver.n_actions, n_pol, *tail)
    out: NDArray[np.float64] = np.moveaxis(nxt, 2, 0)
    return out


def policy_value_operators(
    transition: Transition,
    policies: NDArray[np.float64],
    terminal_mask: NDArray[np.bool_] | None = None,
    gamma: float = DEFAULT_GAMMA,
) -> NDArray[np.float64]:
    """``(P, S, S)``: ``M_π = (I − γ P_π)^{-1}`` on the non-terminal states (zero rows/columns on terminals).

    ``V^π = M_π R_π`` with ``R_π(s) = Σ_a π(a|s) r̄(s, a)`` for *any* ``(S, A)`` reward table, so
    ``M_π`` is the successor representation: the successor features of one-hot (s, a) features are
    ``ψ_V^π(s)[(s', a')] = M_π(s, s') π(a'|s')``, stored in ``S·S`` instead of ``S·S·A`` numbers.

    Args:
        transition: ``(S, A, S)`` dense or ``(S·A, S)`` sparse.
        policies: ``(P, S, A)`` (or one ``(S, A)`` policy, giving ``(1, S, S)``).
        terminal_mask: ``(S,)``.
        gamma: discount in ``[0, 1]``.
    """
    gamma = check_gamma(gamma)
    p, s_count, a_count = as_transition(transition)
    pi, _ = check_policies(policies, s_count, a_count)
    term = check_terminal_mask(terminal_mask, s_count)
    if gamma == 1.0:
        check_proper(p, pi, term)
    eye = np.broadcast_to(np.eye(s_count), (pi.shape[0], s_count, s_count)).copy()
    eye[:, term] = 0.0
    return policy_solver(p, term, gamma).solve(pi, eye)


# --------------------------------------------------------------------------- the policy set Π


@dataclass(frozen=True)
class PolicySet:
    """A set Π of policies for the successor-feature approximation of V* (Algorithm 1, Eq. 7).

    Successor features are not stored: they are computed for whatever feature space a learner uses
    (:meth:`successor_features`). Arrays are read-only.
    """

    policies: NDArray[np.float64]
    """``(P, S, A)``: action probabilities of each policy."""
    weights: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 0)))
    """``(P, K)``: the reward weights each policy is max-entropy optimal for (NaN rows where unknown)."""
    gamma: float = DEFAULT_GAMMA
    """Discount the policies were planned with."""

    def __post_init__(self) -> None:
        pi = np.asarray(self.policies, dtype=np.float64)
        if pi.ndim != 3:
            raise ValueError(f"PolicySet: policies must have shape (P, S, A), got {pi.shape}")
        check_policies(pi, pi.shape[1], pi.shape[2])
        w = np.asarray(self.weights, dtype=np.float64)
        if w.size == 0:
            w = np.full((pi.shape[0], 0), np.nan)
        if w.ndim != 2 or w.shape[0] != pi.shape[0]:
            raise ValueError(f"PolicySet: weights must have shape ({pi.shape[0]}, K), got {w.shape}")
        object.__setattr__(self, "policies", readonly(pi))
        object.__setattr__(self, "weights", readonly(w))
        object.__setattr__(self, "gamma", check_gamma(self.gamma))

    def __len__(self) -> int:
        return int(self.policies.shape[0])

    @property
    def n_states(self) -> int:
        return int(self.policies.shape[1])

    @property
    def n_actions(self) -> int:
        return int(self.policies.shape[2])

    def contains(self, policy: NDArray[np.float64], atol: float = 1e-9) -> bool:
        """Whether ``policy (S, A)`` equals one of the set's policies."""
        return bool(np.any(np.all(np.abs(self.policies - np.asarray(policy)[None]) <= atol, axis=(1, 2))))

    def with_policies(self, extra: NDArray[np.float64]) -> PolicySet:
        """A new set with ``extra (M, S, A)`` (or one ``(S, A)``) policies appended (e.g. π* for a test)."""
        extra = np.asarray(extra, dtype=np.float64)
        if extra.ndim == 2:
            extra = extra[None]
        k = self.weights.shape[1]
        return PolicySet(
            np.concatenate([self.policies, extra]),
            np.concatenate([self.weights, np.full((extra.shape[0], k), np.nan)]),
            self.gamma,
        )

    def successor_features(
        self,
        transition: Transition,
        expected_features: NDArray[np.float64],
        terminal_mask: NDArray[np.bool_] | None = None,
        gamma: float | None = None,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(psi_v (P, S, K), psi_q (P, S, A, K))`` for these policies (see :func:`successor_features`)."""
        return successor_features(
            transition,
            expected_features,
            self.policies,
            terminal_mask,
            self.gamma if gamma is None else gamma,
        )

    def save(self, path: str | Path) -> None:
        """Write the folder ``path`` (``config.json`` + ``arrays.npz``; see :mod:`rlhf.persistence`)."""
        with atomic_folder(path) as folder:
            self.write(folder)

    def write(self, folder: Path) -> None:
        """Write into an existing empty ``folder`` (how a learner saves its Π inside its own folder)."""
        config = {
            "class": type(self).__name__,
            "format_version": POLICY_SET_FORMAT_VERSION,
            "n_policies": len(self),
            "n_states": self.n_states,
            "n_actions": self.n_actions,
            "gamma": self.gamma,
        }
        write_folder(folder, config, {"policies": self.policies, "weights": self.weights})

    @classmethod
    def load(cls, path: str | Path) -> PolicySet:
        """Read a folder written by :meth:`save`.

        Raises:
            ValueError: a missing, corrupt or inconsistent file (one line naming it).
        """
        config = read_config(path, cls.__name__, POLICY_SET_FORMAT_VERSION)
        arrays = read_arrays(path, ("policies", "weights"))
        shape = (config.get("n_policies"), config.get("n_states"), config.get("n_actions"))
        if arrays["policies"].shape != shape:
            raise ValueError(f"{path}: policies of shape {arrays['policies'].shape}, the config says {shape}")
        gamma = config.get("gamma")
        if not isinstance(gamma, (int, float)) or isinstance(gamma, bool):
            raise ValueError(f"{path}: config gamma {gamma!r} is not a number")
        try:
            return cls(arrays["policies"], arrays["weights"], float(gamma))
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None


def _draw_distinct(
    s_count: int,
    plan: Callable[[list[NDArray[np.float64]]], list[NDArray[np.float64]]],
    seen: set[bytes],
    rng: np.random.Generator,
    values: NDArray[np.float64],
    k: int,
    n_policies: int,
    max_duplicates: int,
) -> tuple[list[NDArray[np.float64]], list[NDArray[np.float64]]]:
    """Draw weights ``(k,)`` from ``values`` and plan them until ``n_policies`` new policies or
    ``max_duplicates`` repeats (of ``seen``): ``(policies, weights)`` kept.

    Draws are planned a batch at a time from a copy of ``rng``; then ``rng`` itself makes exactly the
    draws the one-at-a-time loop would have made, so it ends in the same state."""
    kept: list[NDArray[np.float64]] = []
    kept_w: list[NDArray[np.float64]] = []
    duplicates = drawn = 0
    ahead = copy.deepcopy(rng)
    while len(kept) < n_policies and duplicates < max_duplicates:
        batch = min(max(1, _PLAN_ENTRIES // s_count), _PLAN_BATCH, n_policies - len(kept))
        ws = [ahead.choice(values, size=k) for _ in range(batch)]
        for w, pi in zip(ws, plan(ws)):
            drawn += 1
            key = pi.tobytes()
            if key in seen:
                duplicates += 1
            else:
                seen.add(key)
                kept.append(pi)
                kept_w.append(w)
            if len(kept) == n_policies or duplicates == max_duplicates:
                break
    for _ in range(drawn):
        rng.choice(values, size=k)
    return kept, kept_w


def generate_policy_set(
    transition: Transition,
    expected_features: NDArray[np.float64],
    terminal_mask: NDArray[np.bool_] | None,
    true_weights: NDArray[np.float64] | None,
    rng: np.random.Generator,
    n_policies: int = 100,
    gamma: float = DEFAULT_GAMMA,
    weight_values: Sequence[float] = REFERENCE_WEIGHT_VALUES,
    max_duplicates: int = 100,
    tie_tol: float = GREEDY_TIE_TOL,
) -> PolicySet:
    """Random policy set Π as in the reference (REFERENCE A4), without the true reward's optimal policy.

    Repeats: draw each of the K reward weights uniformly from ``weight_values``, plan exactly
    (policy iteration, γ), take the maximum-entropy optimal policy; keep it unless it equals a policy
    already kept or the maximum-entropy optimal policy of ``true_weights`` (these count as duplicates).
    Stops with ``n_policies`` policies or after ``max_duplicates`` duplicates. (The draws are planned
    in batches by :func:`rlhf.planning.warm_policy_iterations`; the set, and the state ``rng`` is left
    in, are those of planning one draw at a time.)

    Args:
        transition: ``(S, A, S)`` dense or ``(S·A, S)`` sparse.
        expected_features: ``(S, A, K)`` expected reward features (the MDP's K features, e.g. 6).
        terminal_mask: ``(S,)``.
        true_weights: ``(K,)`` the true reward weights whose optimal policy is excluded (None: exclude
            nothing).
        rng: the only source of randomness.
        n_policies: maximum size of Π.
        gamma: planning discount (0.999 in the reference).
        weight_values: values each weight is drawn from.
        max_duplicates: stop after this many rejected draws.
        tie_tol: tolerance of the maximum-entropy policy.

    Returns:
        A :class:`PolicySet` (its ``weights`` are the drawn weight vectors).
    """
    gamma = check_gamma(gamma)
    p, s_count, a_count = as_transition(transition)
    phi = check_features(expected_features, s_count, a_count).copy()
    term = check_terminal_mask(terminal_mask, s_count)
    phi[term] = 0.0
    k = phi.shape[2]
    values = np.asarray(weight_values, dtype=np.float64)
    if values.ndim != 1 or values.size == 0:
        raise ValueError(f"weight_values: expected a non-empty list of numbers, got {weight_values!r}")
    if n_policies < 1 or max_duplicates < 0:
        raise ValueError(
            f"generate_policy_set: expected n_policies >= 1 and max_duplicates >= 0, got {n_policies}, {max_duplicates}"
        )

    solver = policy_solver(p, term, gamma)

    def plan(ws: list[NDArray[np.float64]]) -> list[NDArray[np.float64]]:
        r = np.stack([phi @ w for w in ws])  # each table as phi @ w alone (the same bits)
        if len(ws) == 1:  # a large MDP: the one-table loop (no batch bookkeeping)
            results = [warm_policy_iteration(p, r[0], term, gamma, np.argmax(r[0], axis=1), 1000, solver)]
        else:
            results = warm_policy_iterations(solver, r, np.argmax(r, axis=2), 1000)
        if not all(res.converged for res in results):
            raise ValueError("generate_policy_set: policy iteration found no fixed point within 1000 rounds")
        return [max_entropy_optimal_policy(res.q_values, tie_tol) for res in results]

    seen: set[bytes] = set()
    if true_weights is not None:
        tw = np.asarray(true_weights, dtype=np.float64)
        if tw.shape != (k,):
            raise ValueError(f"true_weights: expected shape ({k},), got {tw.shape}")
        seen.add(plan([tw])[0].tobytes())
    kept, kept_w = _draw_distinct(s_count, plan, seen, rng, values, k, n_policies, max_duplicates)
    if not kept:
        raise ValueError("generate_policy_set: every drawn policy was a duplicate or the true optimal policy")
    return PolicySet(np.stack(kept), np.stack(kept_w), gamma)
