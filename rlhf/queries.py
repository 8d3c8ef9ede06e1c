"""Query selection for an online preference loop: which candidate pairs to ask the teacher about.

Every selector meets one Protocol, :class:`QuerySelector`: ``select(first, second, n, rng, scorer)``
returns the indices of ``n`` distinct candidate pairs. A selector that needs a model asks a
:class:`PairScorer` — anything that gives, for each of ``k`` members of an ensemble (or ``k``
posterior samples), the log-odds ``ℓ_m = log P_m(σ1 ≻ σ2) / P_m(σ2 ≻ σ1)`` of every candidate pair under
a named preference model (:data:`LogitModel`):

* ``"fitted"``: the model the learner fits (partial return for an r̂ learner, regret for a regret
  learner);
* ``"regret"``: the regret model (thesis Eqs. 5–6) of each member's belief: ``ℓ_m = β (Σ_t Â_m(σ1, t)
  − Σ_t Â_m(σ2, t))`` with ``Â_m = A*_{r̂_m}`` for a reward learner (planned exactly) or the learned
  Â* itself;
* ``"partial_return"``: ``ℓ_m = β (Σ_t r̂_m(σ1, t) − Σ_t r̂_m(σ2, t))`` (Eq. 2).

Selectors (``p_m = logistic(ℓ_m)``, ``p̄ = (1/k) Σ_m p_m``, ``H(p) = −p log p − (1 − p) log(1 − p)``):

* :class:`UniformSelector`: ``n`` candidates uniformly at random, without replacement;
* :class:`DisagreementSelector` (imitation's active selection): the ``n`` pairs with the largest
  variance of the members' preference probabilities, ``Var_m[p_m] = (1/k) Σ_m (p_m − p̄)²``;
* :class:`MutualInformationSelector` (BALD, Houlsby et al. 2011): the ``n`` pairs with the largest
  mutual information between the teacher's label ``y`` and the member ``m`` (a sample of the
  posterior over r̂ or Â*), ``I(y; m) = H(p̄) − (1/k) Σ_m H(p_m)``, in nats, in ``[0, log 2]``.
  With ``model="regret"`` (the default) it is the **regret-aware** selector: the expected
  information about r̂ / Â* carried by the label *if the teacher follows the regret model*.

Both scores are 0 when the members agree, whatever they agree on, and are invariant to swapping a
pair's segments (``ℓ → −ℓ``) and to the order of the members. Ties are broken uniformly at random
from ``rng`` (so, with no information at all, every selector is the uniform one).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray
from scipy.special import expit, xlogy

from rlhf.rollouts import RolloutSegments

__all__ = [
    "LOGIT_MODELS",
    "SELECTORS",
    "DisagreementSelector",
    "LogitModel",
    "MutualInformationSelector",
    "PairScorer",
    "QuerySelector",
    "UniformSelector",
    "bernoulli_entropy",
    "disagreement",
    "make_selector",
    "mutual_information",
    "table_logits",
    "top_n",
]

LogitModel = Literal["fitted", "regret", "partial_return"]
LOGIT_MODELS: tuple[str, ...] = ("fitted", "regret", "partial_return")


@runtime_checkable
class PairScorer(Protocol):
    """An ensemble (or posterior sample) of ``k`` preference predictors over candidate pairs."""

    def member_logits(
        self, first: RolloutSegments, second: RolloutSegments, model: LogitModel
    ) -> NDArray[np.float64]:
        """``(k, N)``: each member's log-odds that ``first[i] ≻ second[i]`` under ``model``."""
        ...


@runtime_checkable
class QuerySelector(Protocol):
    """Chooses which candidate pairs to ask the teacher about."""

    @property
    def name(self) -> str:
        """Short name (used in method names: ``uniform``, ``disagreement``, ``regret_aware``)."""
        ...

    def select(
        self,
        first: RolloutSegments,
        second: RolloutSegments,
        n: int,
        rng: np.random.Generator,
        scorer: PairScorer | None = None,
    ) -> NDArray[np.int64]:
        """``(min(n, N),)`` distinct indices into the ``N`` candidate pairs, best first."""
        ...


# --------------------------------------------------------------------------- scores


def bernoulli_entropy(p: NDArray[np.float64]) -> NDArray[np.float64]:
    """``H(p) = −p log p − (1 − p) log(1 − p)`` in nats (0 at p ∈ {0, 1})."""
    p = np.asarray(p, dtype=np.float64)
    return np.asarray(-(xlogy(p, p) + xlogy(1.0 - p, 1.0 - p)))


def _check_logits(logits: NDArray[np.float64]) -> NDArray[np.float64]:
    arr = np.asarray(logits, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[0] < 1:
        raise ValueError(f"logits: expected a (k, N) array with k >= 1 members, got shape {arr.shape}")
    if np.any(np.isnan(arr)):
        raise ValueError("logits: contain NaN")
    return arr


def disagreement(logits: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(N,)``: ``Var_m[logistic(ℓ_m)]`` over the ``k`` members (population variance), in ``[0, 1/4]``."""
    p = expit(_check_logits(logits))
    return np.asarray(p.var(axis=0))


def mutual_information(logits: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(N,)``: BALD's ``H(p̄) − mean_m H(p_m)`` with ``p_m = logistic(ℓ_m)``, in nats, in ``[0, log 2]``."""
    p = expit(_check_logits(logits))
    mi = bernoulli_entropy(p.mean(axis=0)) - bernoulli_entropy(p).mean(axis=0)
    return np.asarray(np.clip(mi, 0.0, np.log(2.0)))


def table_logits(
    tables: NDArray[np.float64], first: RolloutSegments, second: RolloutSegments, beta: float = 1.0
) -> NDArray[np.float64]:
    """``(k, N)``: ``β (Σ_t g_m(s_t, a_t) over σ1 − the same over σ2)`` for ``k`` tables ``g_m (S, A)``.

    Read at the segments' tabular states; absorbing transitions contribute 0 (SPEC §1).

    Raises:
        ValueError: segments without tabular states, or states/actions outside the tables.
    """
    g = np.asarray(tables, dtype=np.float64)
    if g.ndim != 3:
        raise ValueError(f"tables: expected (k, S, A), got shape {g.shape}")
    return beta * (_segment_sums(g, first) - _segment_sums(g, second))


def _segment_sums(g: NDArray[np.float64], seg: RolloutSegments) -> NDArray[np.float64]:
    if seg.states is None:
        raise ValueError("table_logits: the segments have no tabular states (info['state'])")
    _, s_count, a_count = g.shape
    if len(seg) and (seg.states.max() >= s_count or seg.n_actions != a_count):
        raise ValueError(
            f"table_logits: segments (states up to {seg.states.max()}, {seg.n_actions} actions) do not fit "
            f"tables of {s_count} states and {a_count} actions"
        )
    values = g[:, seg.states[:, :-1], seg.actions]  # (k, N, L)
    return np.asarray(np.where(seg.absorbing[None], 0.0, values).sum(axis=2))


def top_n(scores: NDArray[np.float64], n: int, rng: np.random.Generator) -> NDArray[np.int64]:
    """Indices of the ``min(n, N)`` largest scores, best first; equal scores in random order (``rng``)."""
    s = np.asarray(scores, dtype=np.float64)
    if s.ndim != 1 or np.any(np.isnan(s)):
        raise ValueError(f"scores: expected a (N,) array without NaN, got shape {s.shape}")
    order = rng.permutation(s.shape[0])
    ranked = order[np.argsort(-s[order], kind="stable")]
    return np.asarray(ranked[: max(0, min(int(n), s.shape[0]))], dtype=np.int64)


# --------------------------------------------------------------------------- selectors


def _check_request(first: RolloutSegments, second: RolloutSegments, n: int) -> int:
    if len(first) != len(second):
        raise ValueError(f"select: {len(first)} first segments but {len(second)} second ones")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise ValueError(f"select: n must be an integer >= 0, got {n!r}")
    return int(n)


def _scored_logits(
    scorer: PairScorer | None, first: RolloutSegments, second: RolloutSegments, model: LogitModel, who: str
) -> NDArray[np.float64]:
    if not isinstance(scorer, PairScorer):
        raise TypeError(f"{who}: needs a scorer with member_logits(first, second, model), got {scorer!r}")
    logits = _check_logits(scorer.member_logits(first, second, model))
    if logits.shape[1] != len(first):
        raise ValueError(f"{who}: the scorer gave {logits.shape[1]} logits for {len(first)} pairs")
    return logits


@dataclass(frozen=True)
class UniformSelector:
    """``n`` candidate pairs uniformly at random, without replacement (imitation's default)."""

    name: str = "uniform"

    def select(
        self,
        first: RolloutSegments,
        second: RolloutSegments,
        n: int,
        rng: np.random.Generator,
        scorer: PairScorer | None = None,
    ) -> NDArray[np.int64]:
        n = _check_request(first, second, n)
        return np.asarray(rng.permutation(len(first))[: min(n, len(first))], dtype=np.int64)


@dataclass(frozen=True)
class _EnsembleSelector:
    """The ``n`` pairs scoring highest under :meth:`criterion` of the members' ``(k, N)`` log-odds."""

    model: LogitModel = "fitted"
    name: str = ""

    def __post_init__(self) -> None:
        if self.model not in LOGIT_MODELS:
            raise ValueError(
                f"{type(self).__name__}: model must be one of {LOGIT_MODELS}, got {self.model!r}"
            )

    @staticmethod
    def criterion(logits: NDArray[np.float64]) -> NDArray[np.float64]:
        raise NotImplementedError

    def select(
        self,
        first: RolloutSegments,
        second: RolloutSegments,
        n: int,
        rng: np.random.Generator,
        scorer: PairScorer | None = None,
    ) -> NDArray[np.int64]:
        n = _check_request(first, second, n)
        logits = _scored_logits(scorer, first, second, self.model, type(self).__name__)
        return top_n(self.criterion(logits), n, rng)


@dataclass(frozen=True)
class DisagreementSelector(_EnsembleSelector):
    """The pairs with the largest variance of the members' ``P(σ1 ≻ σ2)`` (imitation's ensemble rule).

    Args:
        model: which preference model's logits the members are read with (default: the fitted one).
    """

    model: LogitModel = "fitted"
    name: str = "disagreement"
    criterion = staticmethod(disagreement)


@dataclass(frozen=True)
class MutualInformationSelector(_EnsembleSelector):
    """The pairs with the largest mutual information between label and member (BALD).

    With ``model="regret"`` (default) this is the regret-aware selector: the information is computed
    with regret logits (Eqs. 5–6), not partial-return ones.
    """

    model: LogitModel = "regret"
    name: str = "regret_aware"
    criterion = staticmethod(mutual_information)


SELECTORS: tuple[str, ...] = ("uniform", "disagreement", "regret_aware", "mutual_information")
"""Names :func:`make_selector` knows (``mutual_information`` = BALD on the fitted model's logits)."""


def make_selector(name: str) -> QuerySelector:
    """The selector called ``name`` (one of :data:`SELECTORS`)."""
    if name == "uniform":
        return UniformSelector()
    if name == "disagreement":
        return DisagreementSelector()
    if name == "regret_aware":
        return MutualInformationSelector()
    if name == "mutual_information":
        return MutualInformationSelector(model="fitted", name="mutual_information")
    raise ValueError(f"selector: expected one of {SELECTORS}, got {name!r}")
