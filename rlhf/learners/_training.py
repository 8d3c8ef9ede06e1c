"""The optimisation loop's parts: optimiser construction, one step (hand-derived or autograd), minibatches
and best-loss selection. Every step is ``torch.optim``'s Adam or L-BFGS.

The autograd steps use the optimiser objects (``torch.optim.Adam``, ``torch.optim.LBFGS``). The
hand-derived steps call the functional form of the same update, ``torch.optim.adam.adam`` (public:
the function ``Adam.step`` runs) with ``fused=True``, on moments kept here: ``Adam.step`` adds about
60 µs of bookkeeping per call and its first construction imports TorchDynamo (≈ 1.5 s of CPU per
process), more than a whole hand-derived step costs (``benchmarks/learning.py``).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from stable_baselines3.common.logger import HumanOutputFormat, KVWriter, Logger
from torch.optim.adam import adam as adam_update

from rlhf.learners._gradients import ScoreVJP, TrainingData, analytic_gradient, loss_and_gradients
from rlhf.learners._host_steps import HostAdam, HostLabels, Kernel, host_kernel
from rlhf.learners._pair_statistics import PairStatistics, training_targets
from rlhf.models import PairBatch, PreferenceModel, ScoreModel

__all__ = [
    "AnalyticStep",
    "AutogradStep",
    "BestParameters",
    "HostStep",
    "Minibatches",
    "OptimizerName",
    "StepSettings",
    "analytic_step",
    "data_objective",
    "make_optimizer",
    "objective",
    "pair_accuracy",
    "resolve_device",
    "silent_logger",
    "warmup_factor",
]

OptimizerName = Literal["adam", "lbfgs", "quasi_newton"]


def make_optimizer(
    params: Sequence[torch.nn.Parameter], name: OptimizerName, learning_rate: float, warmup_steps: int
) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LambdaLR | None]:
    """``torch.optim.Adam`` or ``torch.optim.LBFGS`` (strong-Wolfe line search, one iteration per step),
    with a linear learning-rate warm-up over ``warmup_steps`` steps."""
    opt: torch.optim.Optimizer
    if name == "adam":
        opt = torch.optim.Adam(params, lr=learning_rate)
    else:
        opt = torch.optim.LBFGS(
            params, lr=learning_rate, max_iter=1, history_size=20, line_search_fn="strong_wolfe"
        )
    scheduler = None
    if warmup_steps > 0:
        scheduler = torch.optim.lr_scheduler.LambdaLR(opt, lambda i: warmup_factor(i + 1, warmup_steps))
    return opt, scheduler


def warmup_factor(step: int, warmup_steps: int) -> float:
    """The learning-rate factor of optimisation step ``step`` (1-based): ``min(1, step / warmup_steps)``."""
    return min(1.0, step / warmup_steps) if warmup_steps > 0 else 1.0


def objective(
    model: PreferenceModel[ScoreModel], pairs: PairBatch, weight_decay: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 1 (mean cross-entropy with soft labels, by ``binary_cross_entropy_with_logits``) plus
    ``weight_decay · ‖θ‖² / 2`` over the score's parameters; returns ``(loss, logits.detach())``."""
    logits = model.logits(pairs)
    loss = F.binary_cross_entropy_with_logits(logits, pairs.labels)
    if weight_decay:
        loss = loss + 0.5 * weight_decay * sum((p**2).sum() for p in model.score.parameters())
    return loss, logits.detach()


def data_objective(
    model: PreferenceModel[ScoreModel], data: TrainingData, weight_decay: float, host: bool = True
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`objective` on pairs, or on their sufficient statistics through the score's hand-derived
    forward (no autograd graph; one logit per distinct row): with ``host``, the
    :func:`~rlhf.learners._host_steps.host_kernel` where the score has one (what :class:`HostStep` trains
    on, so the loss and accuracy reported are those of the steps' arithmetic), else torch ops."""
    if isinstance(data, PairBatch):
        return objective(model, data, weight_decay)
    kernel = host_kernel(model.score, data) if host else None
    if kernel is not None:
        beta = math.exp(float(model.scale.log_beta))
        d = kernel()[0]
        z = d if beta == 1.0 else d * beta
        value = HostLabels(data.labels).evaluate(z)[0]
        if weight_decay:
            value += (
                0.5 * weight_decay * sum(float((p.detach() ** 2).sum()) for p in model.score.parameters())
            )
        return torch.tensor(value, dtype=torch.float64), torch.from_numpy(z)
    vjp = analytic_gradient(model.score, data)
    if vjp is None:
        raise ValueError(f"{type(model.score).__name__}: no hand-derived forward for pair statistics")
    with torch.no_grad():
        logits = model.scale() * vjp(None)[0]
        loss = data.labels.loss(logits)
        if weight_decay:
            loss = loss + 0.5 * weight_decay * sum((p**2).sum() for p in model.score.parameters())
    return loss, logits


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """``"auto"`` → CUDA when available, else CPU."""
    if isinstance(device, torch.device):
        return device
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        return torch.device(device)
    except RuntimeError as e:
        raise ValueError(f"device: {e}") from None


def silent_logger(verbose: int) -> Logger:
    formats: list[KVWriter] = [HumanOutputFormat(sys.stdout)] if verbose >= 1 else []
    return Logger(folder=None, output_formats=formats)


def pair_accuracy(logits: torch.Tensor, labels: torch.Tensor) -> float:
    decided = labels != 0.5
    if not bool(decided.any()):
        return float("nan")
    correct = (logits[decided] > 0) == (labels[decided] > 0.5)
    return float(correct.double().mean())


class BestParameters:
    """The parameters with the lowest (full-batch) loss seen, kept on the device: no host sync per step.

    A step's loss is that of the parameters *before* the step; :meth:`observe` must see them then.
    On the CPU the comparison is in Python and the copy goes through NumPy views (no torch call).
    """

    def __init__(self, params: Sequence[torch.nn.Parameter], enabled: bool, device: torch.device) -> None:
        self.enabled = enabled
        self._loss = torch.tensor(math.inf, dtype=torch.float64, device=device)
        self.state = [p.detach().clone() for p in params] if enabled else []
        self.on_host = torch.device(device).type == "cpu"
        self._host_state = [b.numpy() for b in self.state] if self.on_host else []
        self._best = math.inf

    @property
    def loss(self) -> torch.Tensor:
        """The lowest loss seen (``inf`` before the first)."""
        if self.on_host:
            return torch.tensor(self._best, dtype=torch.float64)
        return self._loss

    def observe(self, loss: torch.Tensor, params: Sequence[torch.Tensor]) -> None:
        if not self.enabled:
            return
        if self.on_host:  # reading a CPU scalar is no device sync: compare in Python, copy when better
            self.observe_host(float(loss), [p.detach().numpy() for p in params])
            return
        if torch.is_grad_enabled():
            with torch.no_grad():
                self._observe(loss, params)
        else:
            self._observe(loss, params)

    def observe_host(self, loss: float, arrays: Sequence[NDArray[np.float64]]) -> None:
        """:meth:`observe` for CPU parameters given as NumPy arrays (views of their memory)."""
        if self.enabled and loss < self._best:
            self._best = loss
            for b, a in zip(self._host_state, arrays):
                np.copyto(b, a)

    def _observe(self, loss: torch.Tensor, params: Sequence[torch.Tensor]) -> None:
        better = loss < self._loss
        torch.where(better, loss, self._loss, out=self._loss)
        for b, p in zip(self.state, params):
            torch.where(better, p, b, out=b)

    def restore_if_better(self, final_loss: float, params: Sequence[torch.nn.Parameter]) -> float:
        """Put the best parameters back if their loss is below ``final_loss``; return the loss kept."""
        best = float(self.loss)
        if self.enabled and best < final_loss:
            with torch.no_grad():
                for p, v in zip(params, self.state):
                    p.copy_(v)
            return best
        return final_loss


class Minibatches:
    """Pair indices of ``size`` from a fresh random permutation each pass (drawn from ``generator``)."""

    def __init__(self, n: int, size: int, generator: torch.Generator, device: torch.device) -> None:
        self.n, self.size, self.generator, self.device = n, size, generator, device
        self.perm = torch.empty(0, dtype=torch.long)
        self.cursor = 0

    def next(self) -> torch.Tensor:
        if self.cursor + self.size > self.perm.numel():
            self.perm = torch.randperm(self.n, generator=self.generator).to(self.device)
            self.cursor = 0
        rows = self.perm[self.cursor : self.cursor + self.size]
        self.cursor += self.size
        return rows


@dataclass(frozen=True)
class StepSettings:
    """What a hand-derived Adam step (:class:`AnalyticStep`, :class:`HostStep`) takes from its learner."""

    learning_rate: float
    warmup_steps: int
    weight_decay: float
    fit_score: bool
    fit_beta: bool


class AnalyticStep:
    """One Adam step on hand-derived gradients (no autograd graph), by ``torch.optim.adam.adam``.

    Adam's defaults (betas 0.9, 0.999, eps 1e-8, no weight decay or amsgrad) and the learners' linear
    warm-up, exactly as ``torch.optim.Adam`` with a ``LambdaLR`` of :func:`warmup_factor` would step.
    """

    def __init__(
        self,
        model: PreferenceModel[ScoreModel],
        pairs: TrainingData,
        score_vjp: ScoreVJP,
        params: Sequence[torch.nn.Parameter],
        settings: StepSettings,
    ) -> None:
        self.model, self.score_vjp = model, score_vjp
        self.targets = training_targets(pairs)
        self.params: list[torch.Tensor] = list(params)
        self.learning_rate, self.warmup_steps = settings.learning_rate, settings.warmup_steps
        self.weight_decay, self.fit_score, self.fit_beta = (
            settings.weight_decay,
            settings.fit_score,
            settings.fit_beta,
        )
        fixed = None if self.fit_beta else model.scale().detach()
        unit = fixed is not None and fixed.device.type == "cpu" and fixed.numel() == 1 and float(fixed) == 1.0
        self.fixed_beta: torch.Tensor | float | None = 1.0 if unit else fixed
        self.exp_avgs = [torch.zeros_like(p) for p in self.params]
        self.exp_avg_sqs = [torch.zeros_like(p) for p in self.params]
        self.state_steps = [torch.zeros((), dtype=torch.float32, device=p.device) for p in self.params]
        self.fused = all(p.device.type in ("cpu", "cuda") for p in self.params)
        self.step_count = 0

    def __call__(self, rows: torch.Tensor | None, best: BestParameters) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.no_grad():
            loss, z, grads = loss_and_gradients(
                self.model,
                self.score_vjp,
                self.targets.subset(rows),
                rows,
                beta=self.fixed_beta,
                weight_decay=self.weight_decay,
                fit_score=self.fit_score,
                fit_beta=self.fit_beta,
            )
            best.observe(loss, self.params)
            self.step_count += 1
            adam_update(
                self.params,
                grads,
                self.exp_avgs,
                self.exp_avg_sqs,
                [],
                self.state_steps,
                foreach=None if self.fused else True,
                fused=self.fused or None,
                amsgrad=False,
                beta1=0.9,
                beta2=0.999,
                lr=self.learning_rate * warmup_factor(self.step_count, self.warmup_steps),
                weight_decay=0.0,
                eps=1e-8,
                maximize=False,
            )
        return loss, z


class HostStep:
    """:class:`AnalyticStep` on the host: the full-batch step of a :func:`~rlhf.learners._host_steps.host_kernel`
    in NumPy float64 on views of the parameters' memory, Adam as :class:`~rlhf.learners._host_steps.HostAdam`.

    The same loss, gradient (weight decay, fitted β), warm-up and best-loss bookkeeping as
    :class:`AnalyticStep`; returns the loss as a float and the logits as a tensor on the same memory.
    """

    def __init__(
        self,
        model: PreferenceModel[ScoreModel],
        pairs: PairStatistics,
        kernel: Kernel,
        params: Sequence[torch.nn.Parameter],
        settings: StepSettings,
    ) -> None:
        self.kernel, self.labels = kernel, HostLabels(pairs.labels)
        self.arrays: list[NDArray[np.float64]] = [p.detach().numpy() for p in params]
        self.adam = HostAdam(self.arrays)
        self.score_arrays = [q.detach().numpy() for q in model.score.parameters()]
        self.log_beta = model.scale.log_beta.detach().numpy()
        self.learning_rate, self.warmup_steps = settings.learning_rate, settings.warmup_steps
        self.weight_decay, self.fit_score, self.fit_beta = (
            settings.weight_decay,
            settings.fit_score,
            settings.fit_beta,
        )
        self.fixed_beta = None if self.fit_beta else math.exp(float(self.log_beta))
        self.n = self.labels.n_pairs

    def __call__(self, rows: torch.Tensor | None, best: BestParameters) -> tuple[float, torch.Tensor]:
        if rows is not None:
            raise ValueError("host step: full batch only (rows must be None)")
        beta = math.exp(float(self.log_beta)) if self.fixed_beta is None else self.fixed_beta
        d, vjp = self.kernel()
        z = d if beta == 1.0 else d * beta
        loss, residual = self.labels.evaluate(z)
        wd = self.weight_decay
        if wd:
            loss += 0.5 * wd * sum(float((q * q).sum()) for q in self.score_arrays)
        grads: list[NDArray[np.float64]] = []
        if self.fit_score:
            g = vjp(residual) * (beta / self.n)
            grads.append(g + wd * self.score_arrays[0] if wd else g)
        if self.fit_beta:
            grads.append(np.asarray(float(np.dot(residual, z)) / self.n))
        best.observe_host(loss, self.arrays)
        self.adam.step(grads, self.learning_rate * warmup_factor(self.adam.step_count + 1, self.warmup_steps))
        return loss, torch.from_numpy(z)


def analytic_step(
    model: PreferenceModel[ScoreModel],
    pairs: TrainingData,
    score_vjp: ScoreVJP,
    params: Sequence[torch.nn.Parameter],
    *,
    host: bool,
    settings: StepSettings,
) -> AnalyticStep | HostStep:
    """The hand-derived Adam step: :class:`HostStep` where ``host`` is allowed and the score has a host
    kernel on these statistics (CPU, float64, full batch), else :class:`AnalyticStep` (torch ops)."""
    kernel = None if not host or isinstance(pairs, PairBatch) else host_kernel(model.score, pairs)
    if kernel is not None and not isinstance(pairs, PairBatch) and model.scale.log_beta.device.type == "cpu":
        return HostStep(model, pairs, kernel, params, settings=settings)
    return AnalyticStep(model, pairs, score_vjp, params, settings=settings)


class AutogradStep:
    """One optimiser step on autograd gradients of :func:`objective` (Adam, or L-BFGS with a closure)."""

    def __init__(
        self,
        model: PreferenceModel[ScoreModel],
        pairs: PairBatch,
        params: Sequence[torch.nn.Parameter],
        optimizer: torch.optim.Optimizer,
        weight_decay: float,
    ) -> None:
        self.model, self.pairs, self.params = model, pairs, list(params)
        self.optimizer, self.weight_decay = optimizer, weight_decay
        self.lbfgs = isinstance(optimizer, torch.optim.LBFGS)

    def __call__(self, rows: torch.Tensor | None, best: BestParameters) -> tuple[torch.Tensor, torch.Tensor]:
        pairs = self.pairs if rows is None else self.pairs[rows]
        first: dict[str, torch.Tensor] = {}

        def closure() -> torch.Tensor:
            self.optimizer.zero_grad()
            loss, logits = objective(self.model, pairs, self.weight_decay)
            loss.backward()  # type: ignore[no-untyped-call]
            if "loss" not in first:
                first["loss"], first["logits"] = loss.detach(), logits
            return loss

        if self.lbfgs:
            before = [p.detach().clone() for p in self.params]
            self.optimizer.step(closure)  # type: ignore[arg-type]  # LBFGS takes a tensor-returning closure
            best.observe(first["loss"], before)
        else:
            closure()
            best.observe(first["loss"], self.params)
            self.optimizer.step()
        return first["loss"], first["logits"]
