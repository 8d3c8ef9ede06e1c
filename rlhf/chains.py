"""The graph structure of a tabular MDP or of the Markov chain ``P_π`` of one policy.

Which states can terminate, which are trapped, which closed classes pay reward forever: the facts that
decide whether an undiscounted (γ = 1) value is finite. :mod:`rlhf.planning` uses them to refuse, with
a clear error, what a linear solve or value iteration would otherwise get silently wrong.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray
from scipy.sparse import csgraph

from rlhf.arrays import Transition

__all__ = [
    "FIRST_DIVERGENCE_CHECK",
    "DivergenceWatch",
    "backward_closure",
    "closed_class_gain",
    "improper_states",
    "is_deterministic",
    "policy_transition",
    "proves_divergence",
    "trapped_states",
]

FIRST_DIVERGENCE_CHECK = 64
"""At γ = 1, sweeps after which value iteration looks for a proof of divergence (then every doubling)."""


def policy_transition(transition: Transition, policy: NDArray[np.float64]) -> Transition:
    """``P_π (S, S)``: ``Σ_a π(a|s) P(s'|s,a)`` (sparse in, sparse out)."""
    s_count, a_count = policy.shape
    if sp.issparse(transition):
        weights = sp.diags(policy.ravel())
        agg = sp.kron(sp.eye(s_count), np.ones((1, a_count)), format="csr")
        return sp.csr_matrix(agg @ weights @ transition)
    return np.einsum("sa,sat->st", policy, transition)


def is_deterministic(p: Transition) -> bool:
    """Every ``(s, a)`` has a single successor (probability 1)."""
    if sp.issparse(p):
        return bool(np.all(np.asarray(p.max(axis=1).todense()).ravel() == 1.0))
    return bool(np.all(np.asarray(p).max(axis=2) == 1.0))


def backward_closure(
    rev: sp.csr_matrix, seeds: NDArray[np.bool_], blocked: NDArray[np.bool_]
) -> NDArray[np.bool_]:
    """States that can reach ``seeds`` along edges of the reversed graph ``rev``, avoiding ``blocked``."""
    reached = seeds.copy()
    frontier = np.flatnonzero(seeds)
    while frontier.size:
        nxt = np.unique(rev[frontier].indices)
        nxt = nxt[~reached[nxt] & ~blocked[nxt]]
        reached[nxt] = True
        frontier = nxt
    return reached


def _support(matrix: Transition | sp.spmatrix, n_cols: int) -> sp.csr_matrix:
    """The 0/1 pattern of the positive entries of a (rows, n_cols) matrix."""
    graph = sp.csr_matrix(matrix if sp.issparse(matrix) else np.reshape(matrix, (-1, n_cols)))
    graph = sp.csr_matrix(((graph.data > 0).astype(np.int8), graph.indices, graph.indptr), shape=graph.shape)
    graph.eliminate_zeros()
    return graph


def improper_states(p_pi: Transition | sp.spmatrix, term: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """``(S,)``: states from which the chain ``P_π (S, S)`` fails to reach a terminal state with probability 1.

    Absorption is certain from ``s`` iff every state reachable from ``s`` can still reach a terminal.
    """
    rev = _support(p_pi, term.shape[0]).T.tocsr()
    nothing = np.zeros_like(term)
    stuck = ~backward_closure(rev, term, nothing)  # no terminal reachable at all
    improper = backward_closure(rev, stuck, term)  # can reach a stuck state
    improper[term] = False
    return improper


def trapped_states(p: Transition, term: NDArray[np.bool_], s_count: int) -> NDArray[np.bool_]:
    """``(S,)``: states from which no action sequence can reach a terminal state (with positive probability)."""
    graph = _support(p, s_count)
    a_count = graph.shape[0] // s_count
    rows = np.repeat(np.arange(graph.shape[0]) // a_count, np.diff(graph.indptr))
    state_graph = sp.csr_matrix(
        (np.ones(rows.size, dtype=np.int8), (rows, graph.indices)), shape=(s_count, s_count)
    )
    rev = state_graph.T.tocsr()
    return ~backward_closure(rev, term.copy(), np.zeros(s_count, dtype=bool))


def closed_class_gain(
    p_pi: Transition | sp.spmatrix, r_pi: NDArray[np.float64], term: NDArray[np.bool_]
) -> float:
    """The largest average reward per step of a closed communicating class of ``P_π`` without terminals.

    Such a class is never left, so a positive gain there makes the undiscounted value +∞. Returns
    ``-inf`` when every closed class is terminal.

    Args:
        p_pi: ``(S, S)`` chain of one policy.
        r_pi: ``(S,)`` its expected reward per step.
        term: ``(S,)`` terminal states.
    """
    graph = sp.csr_matrix(p_pi)
    graph.eliminate_zeros()
    n_comp, labels = csgraph.connected_components(graph, directed=True, connection="strong")
    coo = graph.tocoo()
    has_exit = np.zeros(n_comp, dtype=bool)
    has_exit[labels[coo.row[labels[coo.row] != labels[coo.col]]]] = True
    has_terminal = np.zeros(n_comp, dtype=bool)
    has_terminal[labels[term]] = True
    closed = np.flatnonzero(~has_exit & ~has_terminal)
    best = -np.inf
    sizes = np.bincount(labels, minlength=n_comp)
    single = closed[sizes[closed] == 1]
    if single.size:  # a state that only loops to itself
        members = np.flatnonzero(np.isin(labels, single))
        best = float(r_pi[members].max())
    for c in closed[sizes[closed] > 1]:
        members = np.flatnonzero(labels == c)
        # Stationary distribution μ of the class: μ (P − I) = 0 with the last equation Σ μ = 1.
        a = sp.lil_matrix(graph[members][:, members].T - sp.identity(members.size))
        a[-1, :] = np.ones(members.size)
        rhs = np.zeros(members.size)
        rhs[-1] = 1.0
        mu = spla.spsolve(a.tocsc(), rhs)
        best = max(best, float(mu @ r_pi[members]))
    return best


class DivergenceWatch:
    """γ = 1: proves V* = +∞ during value iteration as soon as it can (:func:`rlhf.planning.value_iteration`).

    After 64, 128, 256, … sweeps (and on deterministic MDPs at every sweep, by the bound
    ``V_n ≤ S · max(R, 0)``) :meth:`diverged` checks the sufficient conditions of :func:`proves_divergence`.
    """

    def __init__(self, p: Transition, r: NDArray[np.float64], term: NDArray[np.bool_]) -> None:
        self.p, self.r, self.term = p, r, term
        # Deterministic MDPs: without a reachable paying loop every V_n(s) ≤ S · max(R, 0).
        s_count = term.shape[0]
        self.bound = s_count * max(float(r.max()), 0.0) if is_deterministic(p) else np.inf
        self.check_at = FIRST_DIVERGENCE_CHECK
        self.trapped: NDArray[np.bool_] | None = None

    def diverged(
        self, n: int, v: NDArray[np.float64], q: NDArray[np.float64], delta: NDArray[np.float64]
    ) -> bool:
        if float(np.max(v)) > self.bound * (1.0 + 1e-12) + 1e-12:
            return True
        if n != self.check_at:
            return False
        self.check_at *= 2
        if self.trapped is None:
            self.trapped = trapped_states(self.p, self.term, self.term.shape[0])
        return proves_divergence(self.p, self.r, self.term, q, delta, self.trapped)


def proves_divergence(
    p: Transition,
    r: NDArray[np.float64],
    term: NDArray[np.bool_],
    q: NDArray[np.float64],
    delta: NDArray[np.float64],
    trapped: NDArray[np.bool_],
) -> bool:
    """γ = 1: whether the last sweep proves that V* = +∞ somewhere.

    ``q`` are the last sweep's Q-values and ``delta = V_n − V_{n−1}``. Two sufficient conditions:

    * the greedy policy of ``q`` has a closed class without terminals whose average reward per step is
      positive: following it forever from there collects unbounded reward;
    * on the ``trapped`` states (no terminal reachable under any actions) the Bellman operator commutes
      with adding a constant, so ``min δ`` there never decreases: ``min δ > 0`` proves V* = +∞ there.

    (``max δ < 0`` there would prove V* = −∞, but such states — e.g. a house walled in by houses,
    which no episode visits — must not stop the sweeps that the other states' values need.)
    """
    s_count, a_count = q.shape
    eps = 1e-9 * max(1.0, float(np.abs(r).max()))
    if trapped.any() and delta[trapped].min() > eps:
        return True
    pi = np.zeros((s_count, a_count))
    greedy = np.argmax(q, axis=1)  # first index on ties
    pi[np.arange(s_count), greedy] = 1.0
    r_pi = r[np.arange(s_count), greedy]
    return closed_class_gain(policy_transition(p, pi), r_pi, term) > eps
