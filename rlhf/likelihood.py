"""How well each preference model explains a dataset: held-out cross-entropy (thesis §4, Tables 1–2).

For a dataset of pairs with labels ``μ = P(σ1 ≻ σ2)`` and a statistic ``Δ`` per pair, the model is the
one-parameter logistic ``P(σ1 ≻ σ2) = logistic(β Δ)`` with

* partial return (Eq. 2): ``Δ = Σ_σ1 r − Σ_σ2 r``;
* regret (Eqs. 5–6): ``Δ = regret(σ2) − regret(σ1)``, ``regret = −Σ_t A*(s_t, a_t)``;
* uninformed: ``P = 0.5`` always, cross-entropy ``ln 2``.

The loss is the soft-label cross-entropy of Eq. 1,
``−[μ ln logistic(z) + (1 − μ) ln logistic(−z)] = μ softplus(−z) + (1 − μ) softplus(z)`` with
``z = β Δ`` and ``softplus(x) = logaddexp(0, x)``: computed in log space, never by clipping
probabilities (clipping caps a confident mistake's loss and changes the answer).

β ∈ ℝ is fitted by maximum likelihood: the mean loss is convex in β with derivative
``mean(Δ (logistic(β Δ) − μ))``, which is non-decreasing, so its root is found by Brent's method on
``[−beta_bound, beta_bound]`` (the bound is hit only if the training labels are separable by ``Δ``).
The held-out loss is ``k``-fold cross-validated: a seeded permutation is split into ``k`` near-equal
folds, β is refit on the other ``k − 1`` folds, and the loss is averaged over every held-out pair
(each pair is held out exactly once).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import scipy.optimize
import scipy.special
from numpy.typing import NDArray

from rlhf.datasets import PreferenceDataset, check_labels
from rlhf.labelers import SegmentStatistics

UNINFORMED_LOSS = math.log(2.0)
"""Cross-entropy of the uninformed model ``P = 0.5``."""

DEFAULT_BETA_BOUND = 1e3
"""Search interval ``[−bound, bound]`` of the fitted Boltzmann scale."""


def _check_pair(delta: NDArray[Any], labels: NDArray[Any]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    d = np.asarray(delta, dtype=np.float64)
    mu = check_labels(labels)
    if d.shape != mu.shape:
        raise ValueError(f"delta {d.shape} and labels {mu.shape} must have the same shape (N,)")
    if not np.all(np.isfinite(d)):
        raise ValueError("delta: statistics must be finite")
    return d, mu


def pairwise_cross_entropy(logits: NDArray[np.float64], labels: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(N,)``: ``μ softplus(−z) + (1 − μ) softplus(z)`` — Eq. 1 per pair with logits ``z``, in nats."""
    z = np.asarray(logits, dtype=np.float64)
    mu = np.asarray(labels, dtype=np.float64)
    return mu * np.logaddexp(0.0, -z) + (1.0 - mu) * np.logaddexp(0.0, z)


def cross_entropy(logits: NDArray[np.float64], labels: NDArray[np.float64]) -> float:
    """Mean of :func:`pairwise_cross_entropy` (nats)."""
    return float(np.mean(pairwise_cross_entropy(logits, labels)))


def fit_beta(
    delta: NDArray[np.float64], labels: NDArray[np.float64], beta_bound: float = DEFAULT_BETA_BOUND
) -> float:
    """Maximum-likelihood Boltzmann scale β ∈ [−bound, bound] of ``P = logistic(β Δ)``.

    Args:
        delta: ``(N,)`` statistic per pair (``score(first) − score(second)``).
        labels: ``(N,)`` ``P(first ≻ second)``.
        beta_bound: search interval half-width (> 0).

    Returns:
        β (0 when every ``Δ`` is 0: the likelihood does not depend on β).
    """
    d, mu = _check_pair(delta, labels)
    if not beta_bound > 0:
        raise ValueError(f"beta_bound must be > 0, got {beta_bound}")
    if d.size == 0:
        raise ValueError("fit_beta: no data")
    if not np.any(d):
        return 0.0

    def grad(beta: float) -> float:
        return float(np.mean(d * (scipy.special.expit(beta * d) - mu)))

    lo, hi = -float(beta_bound), float(beta_bound)
    g_lo, g_hi = grad(lo), grad(hi)
    if g_lo >= 0:
        return lo
    if g_hi <= 0:
        return hi
    return float(scipy.optimize.brentq(grad, lo, hi, xtol=1e-12, rtol=4 * np.finfo(float).eps, maxiter=500))


def fold_indices(n: int, folds: int, rng: np.random.Generator) -> list[NDArray[np.int64]]:
    """A seeded permutation of ``range(n)`` split into ``folds`` near-equal held-out index sets."""
    if folds < 2:
        raise ValueError(f"folds must be at least 2, got {folds}")
    if n < folds:
        raise ValueError(f"cannot split {n} pairs into {folds} folds")
    return [np.sort(f) for f in np.array_split(rng.permutation(n), folds)]


@dataclass(frozen=True)
class CrossValidation:
    """Result of :func:`cross_validate` for one statistic."""

    loss: float
    """Mean held-out cross-entropy over all pairs (nats)."""
    fold_betas: list[float]
    """β fitted on the training folds of each split."""
    fold_losses: list[float]
    """Mean held-out cross-entropy of each fold."""
    beta: float
    """β fitted on all the data."""
    train_loss: float
    """Cross-entropy on all the data at :attr:`beta`."""


def cross_validate(
    delta: NDArray[np.float64],
    labels: NDArray[np.float64],
    folds: list[NDArray[np.int64]],
    beta_bound: float = DEFAULT_BETA_BOUND,
) -> CrossValidation:
    """k-fold cross-validated cross-entropy of ``logistic(β Δ)`` with β refit on each training split.

    Args:
        delta: ``(N,)`` statistic.
        labels: ``(N,)`` ``P(first ≻ second)``.
        folds: held-out index sets partitioning ``range(N)`` (:func:`fold_indices`).
        beta_bound: see :func:`fit_beta`.
    """
    d, mu = _check_pair(delta, labels)
    seen = np.concatenate(folds) if folds else np.array([], dtype=np.int64)
    if seen.size != d.size or not np.array_equal(np.sort(seen), np.arange(d.size)):
        raise ValueError("folds must partition range(N)")
    held_out = np.empty(d.size)
    betas, losses = [], []
    for test in folds:
        train = np.ones(d.size, dtype=bool)
        train[test] = False
        beta = fit_beta(d[train], mu[train], beta_bound)
        held_out[test] = pairwise_cross_entropy(beta * d[test], mu[test])
        betas.append(beta)
        losses.append(float(held_out[test].mean()))
    beta_all = fit_beta(d, mu, beta_bound)
    return CrossValidation(
        loss=float(held_out.mean()),
        fold_betas=betas,
        fold_losses=losses,
        beta=beta_all,
        train_loss=cross_entropy(beta_all * d, mu),
    )


def preference_deltas(
    dataset: PreferenceDataset, statistics: SegmentStatistics
) -> dict[str, NDArray[np.float64]]:
    """The two models' statistics ``Δ`` per pair (``(N,)`` each), larger = first more preferred.

    ``"partial_return"``: ``Σ_σ1 r − Σ_σ2 r``; ``"regret"``: ``regret(σ2) − regret(σ1)`` (Eq. 5 at
    ``statistics.gamma``).
    """
    return {
        "partial_return": statistics.partial_return(dataset.first)
        - statistics.partial_return(dataset.second),
        "regret": statistics.regret(dataset.second) - statistics.regret(dataset.first),
    }


@dataclass(frozen=True)
class LikelihoodResult:
    """Held-out cross-entropies of one dataset (nats; lower is better)."""

    n: int
    uninformed: float
    partial_return: float
    regret: float
    beta_partial_return: float
    """β of the partial-return model fitted on all pairs."""
    beta_regret: float
    """β of the regret model fitted on all pairs."""
    folds: int
    details: dict[str, Any] = field(default_factory=dict)
    """Per-model fold betas, fold losses and training losses."""

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def likelihood_analysis(
    dataset: PreferenceDataset,
    statistics: SegmentStatistics,
    rng: np.random.Generator,
    folds: int = 10,
    beta_bound: float = DEFAULT_BETA_BOUND,
) -> LikelihoodResult:
    """Cross-validated cross-entropy of the uninformed, partial-return and regret models (Tables 1–2).

    Both models are scored on the same folds (one permutation drawn from ``rng``).

    Args:
        dataset: the preferences.
        statistics: the true reward's exact quantities (:meth:`SegmentStatistics.from_mdp`, usually at
            γ = 1 for the human data).
        rng: draws the fold permutation.
        folds: k.
        beta_bound: see :func:`fit_beta`.
    """
    idx = fold_indices(len(dataset), folds, rng)
    deltas = preference_deltas(dataset, statistics)
    cv = {name: cross_validate(d, dataset.labels, idx, beta_bound) for name, d in deltas.items()}
    return LikelihoodResult(
        n=len(dataset),
        uninformed=UNINFORMED_LOSS,
        partial_return=cv["partial_return"].loss,
        regret=cv["regret"].loss,
        beta_partial_return=cv["partial_return"].beta,
        beta_regret=cv["regret"].beta,
        folds=folds,
        details={name: asdict(c) for name, c in cv.items()},
    )
