"""Quasi-Newton fits of Eq. 1 for the low-dimensional models: ``optimizer="quasi_newton"``.

A linear reward (6 weights), the successor-feature regret model over it and the Boltzmann scale β have
a handful of parameters, and Eq. 1 is smooth in them, so ``scipy.optimize.minimize`` (L-BFGS-B, on
the full batch) reaches the optimum in tens of iterations where Adam takes hundreds or thousands of
steps. Each iteration evaluates the loss and its gradient once per line-search trial:

* a :class:`~rlhf.models.LinearScore` under the partial-return model is a logistic regression on the
  feature differences ``ΔΦ``; the pairs are first reduced to **sufficient statistics** — the distinct
  rows of ``ΔΦ`` with their counts and mean labels — so an evaluation costs ``O(distinct rows)``,
  not ``O(N)`` (1M pairs of 3-step segments have a few thousand distinct rows);
* the table and regret models (successor-feature and exact: :mod:`rlhf.learners._gradients`) run on
  the distinct pairs of distinct segments (:class:`~rlhf.learners._pair_statistics.TablePairs`); the
  rest use autograd on the pairs.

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
from numpy.typing import NDArray

from rlhf.learners._gradients import ScoreVJP, TrainingData, analytic_gradient, loss_and_gradients
from rlhf.learners._pair_statistics import Targets, training_targets
from rlhf.learners._training import objective
from rlhf.models import PairBatch, PreferenceModel, ScoreModel

__all__ = ["QuasiNewtonResult", "fit_quasi_newton"]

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


def _analytic_closure(
    model: PreferenceModel[ScoreModel],
    targets: Targets,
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
                targets,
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
    pairs: TrainingData,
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
        pairs: all training pairs, or their sufficient statistics (:mod:`rlhf.learners._pair_statistics`).
        params: the trainable parameters (score first, then ``log β``), in ``model.parameters()`` order.
        analytic: use the score's hand-derived gradient where it has one
            (:func:`~rlhf.learners._gradients.analytic_gradient`); otherwise autograd (pairs only:
            statistics always use the hand-derived gradient).
        max_iter: cap on the L-BFGS iterations.
        weight_decay: L2 penalty on the score's parameters.
        fit_score, fit_beta: which parameters are trainable.
        gtol: stop when the largest gradient component is below this.
    """
    on_pairs = isinstance(pairs, PairBatch)
    vjp = analytic_gradient(model.score, pairs) if analytic or not on_pairs else None
    if vjp is not None:
        closure = _analytic_closure(model, training_targets(pairs), vjp, weight_decay, fit_score, fit_beta)
    elif isinstance(pairs, PairBatch):
        closure = _autograd_closure(model, pairs, params, weight_decay)
    else:
        raise ValueError(f"{type(model.score).__name__}: no hand-derived gradient for pair statistics")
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
