"""Quasi-Newton fits of Eq. 1 for the low-dimensional models: ``optimizer="quasi_newton"``.

A linear reward (6 weights), the successor-feature regret model over it and the Boltzmann scale β have
a handful of parameters, and Eq. 1 is smooth in them, so ``scipy.optimize.minimize`` (L-BFGS-B, on
the full batch) reaches the optimum in tens of iterations where Adam takes hundreds or thousands of
steps. Each iteration evaluates the loss and its gradient once per line-search trial:

* a :class:`~rlhf.models.LinearScore` under the partial-return model is a logistic regression on the
  feature differences ``ΔΦ``; the pairs are first reduced to **sufficient statistics** — the distinct
  rows of ``ΔΦ`` with their counts and summed labels — so an evaluation costs ``O(distinct rows)``,
  not ``O(N)`` (1M pairs of 3-step segments have a few thousand distinct rows);
* the other models with hand-derived gradients (:mod:`rlhf.learners._gradients`) use them; the rest
  (e.g. the exact regret model, whose gradient is the envelope theorem's) use autograd.

Noiseless labels are separable: the optimum is then at infinite scale and L-BFGS runs until
``n_steps`` iterations (Adam's step budget acts as early stopping there); the option is for noisy
(e.g. human) labels, where the optimum is finite and unique.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.optimize as so
import torch
import torch.nn.functional as F
from numpy.typing import NDArray

from rlhf.learners._gradients import ScoreVJP, analytic_gradient, loss_and_gradients
from rlhf.learners._training import objective
from rlhf.models import LinearScore, PairBatch, PreferenceModel, ScoreModel, feature_difference

__all__ = ["QuasiNewtonResult", "fit_quasi_newton", "grouped_feature_differences"]

Closure = Callable[[], tuple[float, list[torch.Tensor]]]


@dataclass(frozen=True)
class QuasiNewtonResult:
    """What one quasi-Newton fit did."""

    loss: float
    """Final full-batch training loss."""
    n_iter: int
    """L-BFGS iterations."""
    n_evals: int
    """Loss-and-gradient evaluations (line-search trials included)."""
    converged: bool
    message: str


def grouped_feature_differences(
    pairs: PairBatch,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The distinct rows ``D (U, K)`` of ``ΔΦ = Φ(first) − Φ(second)``, their counts ``c (U,)`` and
    summed labels ``y (U,)``: the sufficient statistics of a linear partial-return model."""
    dphi = feature_difference(pairs)
    arr = np.ascontiguousarray(dphi.detach().cpu().numpy()) + 0.0  # + 0.0: −0.0 and 0.0 are one row
    keys = arr.view(np.dtype((np.void, arr.dtype.itemsize * arr.shape[1]))).ravel()
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    rows = torch.as_tensor(arr[first], device=dphi.device)
    inv = torch.as_tensor(inverse.reshape(-1), device=dphi.device)
    counts = torch.bincount(inv, minlength=rows.shape[0]).to(dphi.dtype)
    ysum = torch.zeros(rows.shape[0], dtype=dphi.dtype, device=dphi.device).index_add_(0, inv, pairs.labels)
    return rows, counts, ysum


def _grouped_linear_closure(
    model: PreferenceModel[ScoreModel], pairs: PairBatch, weight_decay: float, fit_score: bool, fit_beta: bool
) -> Closure:
    score = model.score
    assert isinstance(score, LinearScore)
    rows, counts, ysum = grouped_feature_differences(pairs)
    n = float(len(pairs))

    def closure() -> tuple[float, list[torch.Tensor]]:
        with torch.no_grad():
            beta = model.scale()
            z = beta * (rows @ score.weights)
            # Σ_pairs BCE(z, y) = Σ_rows c·softplus(z) − y_sum·z
            loss = (torch.dot(counts, F.softplus(z)) - torch.dot(ysum, z)) / n
            residual = counts * torch.sigmoid(z) - ysum  # Σ over each row's pairs of (σ(z) − y)
            grads: list[torch.Tensor] = []
            if weight_decay:
                loss = loss + 0.5 * weight_decay * (score.weights**2).sum()
            if fit_score:
                g = (beta / n) * (residual @ rows)
                grads.append(g + weight_decay * score.weights if weight_decay else g)
            if fit_beta:
                grads.append(torch.dot(residual, z) / n)
        return float(loss), grads

    return closure


def _analytic_closure(
    model: PreferenceModel[ScoreModel],
    pairs: PairBatch,
    vjp: ScoreVJP,
    weight_decay: float,
    fit_score: bool,
    fit_beta: bool,
) -> Closure:
    def closure() -> tuple[float, list[torch.Tensor]]:
        with torch.no_grad():
            loss, _, grads = loss_and_gradients(
                model,
                vjp,
                pairs.labels,
                None,
                beta=None,
                weight_decay=weight_decay,
                fit_score=fit_score,
                fit_beta=fit_beta,
            )
        return float(loss), grads

    return closure


def _autograd_closure(
    model: PreferenceModel[ScoreModel],
    pairs: PairBatch,
    params: Sequence[torch.nn.Parameter],
    weight_decay: float,
) -> Closure:
    def closure() -> tuple[float, list[torch.Tensor]]:
        loss, _ = objective(model, pairs, weight_decay)
        grads = torch.autograd.grad(loss, list(params))
        return float(loss.detach()), [g.detach() for g in grads]

    return closure


def fit_quasi_newton(
    model: PreferenceModel[ScoreModel],
    pairs: PairBatch,
    params: Sequence[torch.nn.Parameter],
    analytic: bool,
    *,
    max_iter: int,
    weight_decay: float,
    fit_score: bool,
    fit_beta: bool,
    gtol: float = 1e-9,
) -> QuasiNewtonResult:
    """Minimise Eq. 1 (full batch) over ``params`` with L-BFGS-B; leaves the optimum in ``params``.

    Args:
        model: the preference model (score and β).
        pairs: all training pairs.
        params: the trainable parameters (score first, then ``log β``), in ``model.parameters()`` order.
        analytic: use the score's hand-derived gradient where it has one
            (:func:`~rlhf.learners._gradients.analytic_gradient`); otherwise autograd.
        max_iter: cap on the L-BFGS iterations.
        weight_decay: L2 penalty on the score's parameters.
        fit_score, fit_beta: which parameters are trainable.
        gtol: stop when the largest gradient component is below this.
    """
    vjp = analytic_gradient(model.score, pairs) if analytic and type(model.score) is not LinearScore else None
    if type(model.score) is LinearScore:
        closure = _grouped_linear_closure(model, pairs, weight_decay, fit_score, fit_beta)
    elif vjp is not None:
        closure = _analytic_closure(model, pairs, vjp, weight_decay, fit_score, fit_beta)
    else:
        closure = _autograd_closure(model, pairs, params, weight_decay)
    shapes = [p.shape for p in params]
    sizes = [p.numel() for p in params]

    def assign(x: NDArray[np.float64]) -> None:
        with torch.no_grad():
            for p, chunk, shape in zip(params, np.split(x, np.cumsum(sizes)[:-1]), shapes):
                p.copy_(torch.as_tensor(chunk, dtype=p.dtype).reshape(shape))

    def fun(x: NDArray[np.float64]) -> tuple[float, NDArray[np.float64]]:
        assign(x)
        loss, grads = closure()
        if not np.isfinite(loss):
            return np.inf, np.zeros_like(x)
        return loss, np.concatenate([g.detach().cpu().reshape(-1).double().numpy() for g in grads])

    x0 = np.concatenate([p.detach().cpu().reshape(-1).double().numpy() for p in params])
    res = so.minimize(
        fun,
        x0,
        jac=True,
        method="L-BFGS-B",
        options={"maxiter": int(max_iter), "gtol": gtol, "ftol": 1e-15, "maxcor": 20},
    )
    assign(np.asarray(res.x, dtype=np.float64))
    final, _ = closure()
    return QuasiNewtonResult(final, int(res.nit), int(res.nfev), bool(res.success), str(res.message))
