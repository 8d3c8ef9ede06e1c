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
from typing import Protocol

import numpy as np
import scipy.optimize as so
import torch
from numpy.typing import NDArray

from rlhf.learners._gradients import ScoreVJP, TrainingData, analytic_gradient, loss_and_gradients
from rlhf.learners._pair_statistics import GroupedLabels, Targets, training_targets
from rlhf.learners._training import objective
from rlhf.models import PairBatch, PreferenceModel, ScoreModel

__all__ = [
    "GRAM_CHUNK",
    "DenseDesign",
    "LinearDesign",
    "LogisticFit",
    "PairDesign",
    "QuasiNewtonResult",
    "fit_logistic_newton",
    "fit_quasi_newton",
]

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


GRAM_CHUNK = 1 << 16
"""Rows per block when a design's weighted Gram matrix is accumulated (bounds the temporaries)."""


class LinearDesign(Protocol):
    """The ``(R, K)`` design ``X`` of a logistic model (the logit of row ``i`` is ``x_i · w``), by its
    three products; :class:`DenseDesign` holds ``X``, :class:`PairDesign` differences of segment rows."""

    @property
    def n_columns(self) -> int: ...

    def mv(self, w: torch.Tensor) -> torch.Tensor:
        """``(R,)``: ``X w``."""
        ...

    def rmv(self, r: torch.Tensor) -> torch.Tensor:
        """``(K,)``: ``Xᵀ r``."""
        ...

    def gram(self, h: torch.Tensor) -> torch.Tensor:
        """``(K, K)``: ``Xᵀ diag(h) X``."""
        ...


@dataclass(frozen=True)
class DenseDesign:
    """:class:`LinearDesign` of a dense ``(R, K)`` matrix."""

    matrix: torch.Tensor

    @property
    def n_columns(self) -> int:
        return int(self.matrix.shape[1])

    def mv(self, w: torch.Tensor) -> torch.Tensor:
        return torch.mv(self.matrix, w)

    def rmv(self, r: torch.Tensor) -> torch.Tensor:
        return torch.mv(self.matrix.T, r)

    def gram(self, h: torch.Tensor) -> torch.Tensor:
        x = self.matrix
        k = x.shape[1]
        out = x.new_zeros(k, k)
        block = x.new_empty(min(GRAM_CHUNK, x.shape[0]), k)
        for lo in range(0, x.shape[0], GRAM_CHUNK):
            rows = x[lo : lo + GRAM_CHUNK]
            weighted = torch.mul(rows, h[lo : lo + GRAM_CHUNK, None], out=block[: rows.shape[0]])
            out.addmm_(rows.T, weighted)
        return out


@dataclass(frozen=True)
class PairDesign:
    """:class:`LinearDesign` whose row ``i`` is ``segments[first[i]] − segments[second[i]]``
    (``segments (U, K)``): products by gathers and scatter-adds over the pairs and ``(U, K)``
    products, without the ``(R, K)`` matrix (at 1M pairs 44 MB, rebuilt by every product's temporary)."""

    segments: torch.Tensor
    first: torch.Tensor
    second: torch.Tensor

    @property
    def n_columns(self) -> int:
        return int(self.segments.shape[1])

    def dense(self) -> torch.Tensor:
        """The ``(R, K)`` matrix."""
        first = torch.index_select(self.segments, 0, self.first)
        return first.sub_(torch.index_select(self.segments, 0, self.second))

    def mv(self, w: torch.Tensor) -> torch.Tensor:
        s = torch.mv(self.segments, w)
        return torch.index_select(s, 0, self.first) - torch.index_select(s, 0, self.second)

    def rmv(self, r: torch.Tensor) -> torch.Tensor:
        u = self.segments.shape[0]
        g = r.new_zeros(u).index_add_(0, self.first, r).index_add_(0, self.second, r, alpha=-1.0)
        return torch.mv(self.segments.T, g)

    def gram(self, h: torch.Tensor) -> torch.Tensor:
        k, n = self.segments.shape[1], self.first.shape[0]
        out = h.new_zeros(k, k)
        size = min(GRAM_CHUNK, n)
        rows, other, weighted = (h.new_empty(size, k) for _ in range(3))
        for lo in range(0, n, GRAM_CHUNK):
            m = min(GRAM_CHUNK, n - lo)
            x = torch.index_select(self.segments, 0, self.first[lo : lo + m], out=rows[:m])
            x.sub_(torch.index_select(self.segments, 0, self.second[lo : lo + m], out=other[:m]))
            out.addmm_(x.T, torch.mul(x, h[lo : lo + m, None], out=weighted[:m]))
        return out


@dataclass(frozen=True)
class LogisticFit:
    """What one bounded Newton fit of a logistic model did (:func:`fit_logistic_newton`)."""

    weights: torch.Tensor
    """``(K,)``: the last accepted iterate."""
    loss: float
    """Its objective (Eq. 1 plus the L2 penalty)."""
    n_iter: int
    """Newton steps taken (each accepted by the line search)."""
    converged: bool
    """Whether the Newton decrement fell below the tolerance (else the iteration cap or the line search
    stopped it: e.g. separable labels, whose optimum is at infinite scale)."""


def fit_logistic_newton(
    design: torch.Tensor | LinearDesign,
    targets: Targets,
    w0: torch.Tensor,
    *,
    scale: float,
    weight_decay: float,
    max_iter: int,
    tol: float = 1e-12,
) -> LogisticFit:
    """Minimise ``targets.loss(scale · design @ w) + weight_decay · ‖w‖² / 2`` over ``w`` from ``w0`` by
    damped Newton steps (Armijo backtracking), at most ``max_iter`` of them.

    The objective is convex in ``w``; every accepted step lowers it, so the result is never worse than
    ``w0``. Labels that the design separates have their optimum at infinite scale; the iteration cap
    bounds how far the fit goes along it (each step's length stays of the order of 1 / margin there).

    Args:
        design: ``(R, K)`` float64 (or a :class:`LinearDesign`): the logit of row ``i`` is
            ``scale · design[i] @ w``.
        targets: the labels of the rows (per pair, or merged rows with counts).
        w0: ``(K,)`` float64 start.
        scale: the Boltzmann scale β (fixed).
        weight_decay: L2 penalty.
        max_iter: cap on the Newton steps (>= 0).
        tol: stop when half the squared Newton decrement ``−g·p / 2`` is below this.
    """
    n = targets.n_pairs
    counts = targets.counts if isinstance(targets, GroupedLabels) else None
    x: LinearDesign = DenseDesign(design) if isinstance(design, torch.Tensor) else design
    eye = torch.eye(x.n_columns, dtype=torch.float64, device=w0.device)

    def objective_at(w: torch.Tensor) -> tuple[float, torch.Tensor]:
        z = x.mv(w)
        if scale != 1.0:
            z.mul_(scale)
        value = float(targets.loss(z)) + 0.5 * weight_decay * float(w @ w)
        return value, z

    w = w0.detach().to(dtype=torch.float64).clone()
    loss, z = objective_at(w)
    converged = False
    steps = 0
    for _ in range(max_iter):
        g = x.rmv(targets.residual(z)).mul_(scale / n).add_(w, alpha=weight_decay)
        p = torch.sigmoid(z)
        h = p.mul_(1.0 - p)
        if counts is not None:
            h.mul_(counts)
        hess = x.gram(h).mul_(scale * scale / n).add_(eye, alpha=weight_decay)
        ridge = 1e-12 * float(torch.diagonal(hess).abs().max()) + 1e-300
        step = torch.linalg.solve(hess + ridge * eye, -g)
        decrement = -float(g @ step)
        if not decrement > 2.0 * tol:
            converged = True
            break
        t = 1.0
        while t > 1e-10:
            trial_loss, trial_z = objective_at(w + t * step)
            if trial_loss <= loss - 1e-4 * t * decrement:
                break
            t *= 0.5
        else:
            break  # no decrease along the Newton direction: at the optimum to round-off
        w = w + t * step
        loss, z = trial_loss, trial_z
        steps += 1
    return LogisticFit(w, loss, steps, converged)
