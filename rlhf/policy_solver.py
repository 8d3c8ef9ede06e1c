"""The linear solves of policy evaluation, on sparse structure built once per MDP.

Every exact value in ``rlhf`` — policy evaluation, policy iteration, successor features, successor
representations — is a solve of ``(I − γ P_π) X = B`` on the non-terminal states. A
:class:`PolicySolver` reads the transition matrix once: the non-zeros of ``P`` between non-terminal
states, the (state, action) row each comes from, and the fixed sparsity pattern of ``I − γ P_π``
(the same for every policy). A policy's system is then one weighted ``bincount`` over the MDP's
transitions — memory grows with the number of transitions, never with ``S²`` per policy — and

* small systems (at most :data:`DENSE_SOLVE_STATES` non-terminal states) are solved densely,
  batched over policies, in chunks of at most :data:`DENSE_SOLVE_BYTES`;
* larger ones by a sparse LU factorisation (``scipy.sparse.linalg.splu``) per policy, all right-hand
  sides of the policy at once; the last few factorisations are kept and reused when the same policy
  comes back (policy iteration's last round and the successor features of its result, a learner that
  re-plans every step and finds the same optimal policy).

:func:`policy_solver` returns the solver of a transition matrix from a small cache keyed by the
matrix object (checked by a weak reference and a fingerprint of its arrays), so repeated calls on
one MDP build the structure once.
"""

from __future__ import annotations

import weakref
from collections import OrderedDict
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from rlhf.arrays import Transition

__all__ = [
    "DENSE_SOLVE_BYTES",
    "DENSE_SOLVE_STATES",
    "NonTerminatingPolicyError",
    "PolicySolver",
    "policy_solver",
]

DENSE_SOLVE_STATES = 200
"""Systems with at most this many non-terminal states are solved densely (LAPACK beats sparse LU there)."""

DENSE_SOLVE_BYTES = 32 << 20
"""Largest batch of dense ``(I − γ P_π)`` matrices built at once (policies are chunked to fit)."""

_FACTOR_CACHE = 4
_SOLVER_CACHE = 8


class NonTerminatingPolicyError(ValueError):
    """At γ = 1, a policy that never terminates from some start state has no finite value."""


def _csr_of(transition: Transition, n_states: int) -> sp.csr_matrix:
    if sp.issparse(transition):
        return sp.csr_matrix(transition)
    return sp.csr_matrix(np.asarray(transition).reshape(-1, n_states))


class PolicySolver:
    """Solves ``(I − γ P_π) X_π = B_π`` (``X = 0`` on terminal states) for any policies of one MDP.

    Args:
        transition: validated ``(S, A, S)`` dense or ``(S·A, S)`` CSR (:func:`rlhf.arrays.as_transition`).
        terminal_mask: ``(S,)`` bool.
        gamma: discount in ``[0, 1]``.
    """

    def __init__(self, transition: Transition, terminal_mask: NDArray[np.bool_], gamma: float) -> None:
        term = np.asarray(terminal_mask, dtype=bool)
        s_count = int(term.shape[0])
        csr = _csr_of(transition, s_count)
        a_count = csr.shape[0] // s_count
        self.n_states, self.n_actions, self.gamma = s_count, a_count, float(gamma)
        self.terminal_mask = term.copy()
        self.csr = csr
        """``(S·A, S)`` CSR ``P`` (for :meth:`expected_next`)."""
        self.keep = np.flatnonzero(~term)
        n = int(self.keep.size)
        self.n_free = n
        pos = np.full(s_count, -1, dtype=np.int64)
        pos[self.keep] = np.arange(n)
        coo = csr.tocoo()
        rows, cols, vals = coo.row.astype(np.int64), coo.col.astype(np.int64), coo.data.astype(np.float64)
        ps, pc = pos[rows // a_count], pos[cols]
        inside = (ps >= 0) & (pc >= 0) & (vals != 0)
        self._sa_row, self._vals = rows[inside], vals[inside]
        ps, pc = ps[inside], pc[inside]
        diag = np.arange(n, dtype=np.int64)
        key = np.concatenate([pc * n + ps, diag * n + diag])  # column-major: CSC order
        uniq, inverse = np.unique(key, return_inverse=True)
        self._slot = inverse[: ps.size]
        self._diag_slot = inverse[ps.size :]
        self._indices = (uniq % n).astype(np.int32)
        self._indptr = np.concatenate([[0], np.cumsum(np.bincount(uniq // n, minlength=n))]).astype(np.int32)
        self._dense_flat = ps * n + pc
        self._factors: OrderedDict[bytes, Any] = OrderedDict()
        self.successor: NDArray[np.int64] | None = None
        """``(S·A,)`` the one next state of each (s, a) if the MDP is deterministic (else None)."""
        if csr.nnz == csr.shape[0] and np.all(np.diff(csr.indptr) == 1) and np.all(csr.data == 1.0):
            self.successor = csr.indices.astype(np.int64)

    @property
    def dense(self) -> bool:
        """Whether systems are solved densely (few non-terminal states)."""
        return self.n_free <= DENSE_SOLVE_STATES

    def expected_next(self, values: NDArray[np.float64]) -> NDArray[np.float64]:
        """``(S, A, ...)``: ``Σ_s' P(s'|s, a) values[s']`` for ``values (S, ...)``."""
        s_count = self.n_states
        out = self.csr @ np.asarray(values).reshape(s_count, -1)
        return np.asarray(out).reshape((s_count, self.n_actions, *np.shape(values)[1:]))

    def evaluate_actions(
        self, actions: NDArray[np.int64], reward: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """``V (S,)`` of the deterministic policy ``actions (S,)`` for the reward table ``reward (S, A)``."""
        s_count = self.n_states
        r_pi = reward[np.arange(s_count), actions]
        if not self.dense and self.successor is not None and self.gamma < 1.0:
            return self.functional_solve(actions, r_pi)
        pi = np.zeros((1, s_count, self.n_actions))
        pi[0, np.arange(s_count), actions] = 1.0
        values: NDArray[np.float64] = self.solve(pi, r_pi[None])[0]
        return values

    def evaluate_many(self, actions: NDArray[np.int64], rewards: NDArray[np.float64]) -> NDArray[np.float64]:
        """``V (B, S)`` of ``B`` deterministic policies ``actions (B, S)`` for reward tables ``rewards (B, S, A)``.

        Policy by policy the same numbers as :meth:`evaluate_actions`, in one batched solve.
        """
        n_pol, s_count = actions.shape
        r_pi = np.take_along_axis(rewards, actions[:, :, None], axis=2)[:, :, 0]
        if not self.dense and self.successor is not None and self.gamma < 1.0:
            return self.functional_solve_many(actions, r_pi)
        pi = np.zeros((n_pol, s_count, self.n_actions))
        np.put_along_axis(pi, actions[:, :, None], 1.0, axis=2)
        return self.solve(pi, r_pi)

    # ------------------------------------------------------------------ systems
    def system(self, policy: NDArray[np.float64]) -> sp.csc_matrix:
        """``I − γ P_π`` on the non-terminal states, CSC, for one ``(S, A)`` policy."""
        n = self.n_free
        p_pi = np.bincount(
            self._slot, weights=self._vals * policy.reshape(-1)[self._sa_row], minlength=self._indices.size
        )
        data = -self.gamma * p_pi
        data[self._diag_slot] += 1.0
        return sp.csc_matrix((data, self._indices, self._indptr), shape=(n, n))

    def dense_systems(self, policies: NDArray[np.float64]) -> NDArray[np.float64]:
        """``(P, n, n)`` dense ``I − γ P_π`` on the non-terminal states."""
        n_pol, n = policies.shape[0], self.n_free
        weights = self._vals[None] * policies.reshape(n_pol, -1)[:, self._sa_row]
        idx = (np.arange(n_pol)[:, None] * (n * n) + self._dense_flat[None]).reshape(-1)
        p_pi = np.bincount(idx, weights=weights.reshape(-1), minlength=n_pol * n * n).reshape(n_pol, n, n)
        a: NDArray[np.float64] = np.eye(n)[None] - self.gamma * p_pi
        return a

    def factor(self, policy: NDArray[np.float64]) -> Any:
        """The sparse LU factorisation of :meth:`system` (the last few are cached by policy)."""
        key = np.ascontiguousarray(policy, dtype=np.float64).tobytes()
        lu = self._factors.get(key)
        if lu is not None:
            self._factors.move_to_end(key)
            return lu
        try:
            lu = spla.splu(self.system(policy))
        except RuntimeError as e:  # "Factor is exactly singular"
            raise NonTerminatingPolicyError(
                f"singular system (I - gamma P_pi) at gamma = {self.gamma}: {e}; a policy never terminates"
            ) from None
        self._factors[key] = lu
        if len(self._factors) > _FACTOR_CACHE:
            self._factors.popitem(last=False)
        return lu

    # ------------------------------------------------------------------ solves
    def solve(self, policies: NDArray[np.float64], rhs: NDArray[np.float64]) -> NDArray[np.float64]:
        """``X (P, S, ...)`` with ``(I − γ P_π) X_π = rhs_π`` on non-terminal states and 0 on terminals.

        Args:
            policies: ``(P, S, A)``.
            rhs: ``(P, S, ...)``.

        Raises:
            NonTerminatingPolicyError: a singular system (γ = 1 and a policy that never ends).
        """
        n_pol, n, keep = policies.shape[0], self.n_free, self.keep
        out = np.zeros(rhs.shape)
        if n == 0 or n_pol == 0:
            return out
        tail = rhs.shape[2:]
        if not self.dense and self.successor is not None and self.gamma < 1.0:
            actions = self._deterministic_actions(policies)
            if actions is not None:
                for i in range(n_pol):
                    out[i] = self.functional_solve(actions[i], rhs[i])
                return out
        b = np.asarray(rhs[:, keep], dtype=np.float64).reshape(n_pol, n, -1)
        if self.dense:
            chunk = max(1, DENSE_SOLVE_BYTES // (8 * n * n))
            for lo in range(0, n_pol, chunk):
                a = self.dense_systems(policies[lo : lo + chunk])
                try:
                    x = np.linalg.solve(a, b[lo : lo + chunk])
                except np.linalg.LinAlgError as e:
                    raise NonTerminatingPolicyError(
                        f"singular system (I - gamma P_pi) at gamma = {self.gamma}: {e}; a policy never terminates"
                    ) from None
                out[lo : lo + chunk, keep] = x.reshape((x.shape[0], n, *tail))
            return out
        for i in range(n_pol):
            out[i, keep] = self.factor(policies[i]).solve(b[i]).reshape((n, *tail))
        return out

    def _deterministic_actions(self, policies: NDArray[np.float64]) -> NDArray[np.int64] | None:
        """``(P, S)`` actions if every policy is deterministic (one-hot rows), else None."""
        actions: NDArray[np.int64] = policies.argmax(axis=2)
        picked = np.take_along_axis(policies, actions[:, :, None], axis=2)
        return actions if bool(np.all(picked == 1.0)) else None

    def functional_solve(self, actions: NDArray[np.int64], rhs: NDArray[np.float64]) -> NDArray[np.float64]:
        """``X (S, ...)`` for a deterministic policy on a deterministic MDP (γ < 1), without a factorisation.

        ``P_π`` is then a map ``s ↦ next(s)``, and ``X(s) = Σ_t γ^t b(next^t(s))`` is summed by
        doubling: after round k, ``acc = Σ_{t<2^k} γ^t b(next^t(·))`` and ``nxt = next^{2^k}``, so
        ``acc ← acc + γ^{2^k} acc[nxt]``. It stops when every ``nxt`` is terminal (the sum is then
        complete) or ``γ^{2^k} < 1e-20`` (the rest is below round-off: ``|X| ≤ max|b| / (1 − γ)``).
        """
        assert self.successor is not None
        s_count = self.n_states
        term = self.terminal_mask
        nxt = self.successor[np.arange(s_count) * self.n_actions + actions]
        nxt[term] = np.flatnonzero(term)[0] if term.any() else nxt[term]
        acc = np.array(rhs, dtype=np.float64).reshape(s_count, -1)
        acc[term] = 0.0
        g = self.gamma
        while g >= 1e-20 and not bool(term[nxt].all()):
            acc += g * acc[nxt]
            nxt = nxt[nxt]
            g *= g
        out: NDArray[np.float64] = acc.reshape(np.shape(rhs))
        return out

    def functional_solve_many(
        self, actions: NDArray[np.int64], rhs: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """``X (B, S)`` of :meth:`functional_solve` for ``B`` policies ``actions (B, S)`` and ``rhs (B, S)`` at once.

        Every policy's numbers are those of :meth:`functional_solve`: the doubling rounds run until every
        policy's sum is complete, and a round after a policy's own last one adds exact zeros to it (its
        ``nxt`` is terminal everywhere, where ``acc`` is 0).
        """
        assert self.successor is not None
        term = self.terminal_mask
        nxt = self.successor[np.arange(self.n_states)[None] * self.n_actions + actions]
        if term.any():
            nxt[:, term] = np.flatnonzero(term)[0]
        acc = np.array(rhs, dtype=np.float64)
        acc[:, term] = 0.0
        n_pol, s_count = acc.shape
        flat_acc = acc.reshape(-1)  # a view: policy i's state s is entry i·S + s
        flat_nxt = (nxt + np.arange(n_pol)[:, None] * s_count).reshape(-1)
        term_flat = np.tile(term, n_pol)
        g = self.gamma
        while g >= 1e-20 and not bool(term_flat[flat_nxt].all()):
            flat_acc += g * flat_acc[flat_nxt]
            flat_nxt = flat_nxt[flat_nxt]
            g *= g
        return acc


def _fingerprint(transition: Transition) -> tuple[Any, ...]:
    """Cheap identity of a transition matrix's contents: buffers, sizes and, where the arrays are
    writeable, a checksum (so an in-place change rebuilds the solver)."""
    if sp.issparse(transition):
        m = (
            sp.csr_matrix(transition)
            if not isinstance(transition, (sp.csr_matrix, sp.csr_array))
            else transition
        )
        data = m.data
        sums = (float(data.sum()), float(data @ np.arange(data.size, dtype=np.float64)), int(m.indices.sum()))
        return (m.shape, m.nnz, data.ctypes.data, m.indices.ctypes.data, sums)
    arr = np.asarray(transition)
    check: tuple[float, ...] = ()
    if arr.flags.writeable:
        flat = arr.reshape(-1)
        check = (float(flat.sum()), float(flat @ np.arange(flat.size, dtype=np.float64)))
    return (arr.shape, arr.ctypes.data, check)


_solvers: OrderedDict[tuple[Any, ...], tuple[weakref.ref[Any], PolicySolver]] = OrderedDict()


def policy_solver(transition: Transition, terminal_mask: NDArray[np.bool_], gamma: float) -> PolicySolver:
    """The :class:`PolicySolver` of ``(transition, terminal_mask, gamma)``, built once and cached.

    The cache holds the last few solvers, keyed by the transition object (a weak reference, so a
    matrix that is gone never matches), a fingerprint of its arrays, the terminal mask and γ.
    """
    term = np.asarray(terminal_mask, dtype=bool)
    key = (id(transition), _fingerprint(transition), term.tobytes(), float(gamma))
    hit = _solvers.get(key)
    if hit is not None and hit[0]() is transition:
        _solvers.move_to_end(key)
        return hit[1]
    solver = PolicySolver(transition, term, gamma)
    _solvers[key] = (weakref.ref(transition), solver)
    if len(_solvers) > _SOLVER_CACHE:
        _solvers.popitem(last=False)
    return solver
