"""What every preference learner shares: Stable-Baselines3's shape around a score model (thesis Eq. 1, 8).

A learner fits a :class:`~rlhf.models.ScoreModel` ``g`` inside a :class:`~rlhf.models.PreferenceModel`,
``P(σ1 ≻ σ2) = logistic(β · (Σ_t g(σ1, t) − Σ_t g(σ2, t)))``, by minimising the mean cross-entropy
with soft labels (Eq. 1) through a ``torch.optim`` optimiser. SB3's conventions:

* ``learn(dataset, callback=None) -> self``; a callback's ``_on_step`` returning ``False`` stops (a
  plain function is called as ``fn(locals, globals)``; ``locals`` holds ``self``, ``step``,
  ``loss_value`` and ``logits``);
* ``num_timesteps`` counts the **preference pairs processed** (each step adds its batch size: SB3's
  "samples seen"); ``n_updates`` counts optimisation steps;
* logging through an SB3 ``Logger``: ``train/loss``, ``train/accuracy``, ``train/beta``,
  ``train/n_updates``, ``time/time_elapsed``, ``time/total_timesteps``;
* ``save(path)`` / ``Class.load(path, mdp)``: a folder with ``config.json``, ``model.pt`` (a
  ``state_dict``) and the learner's parts (:mod:`rlhf.persistence`); ``device="auto"``; an explicit
  ``seed`` (a ``torch.Generator`` and a NumPy generator; nothing is seeded globally).

With Adam, models with hand-derived gradients (:mod:`rlhf.learners._gradients`) skip autograd
(``gradient="auto"``, the default: on the CPU, full batch, the low-dimensional models step in NumPy,
:mod:`rlhf.learners._host_steps`; ``"analytic"``: the same formulas as torch ops; ``"autograd"``
forces autograd): the same fit to float round-off.
"""

from __future__ import annotations

import math
import time
from abc import abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Generic, Literal, TypeVar, cast

import numpy as np
import torch
from numpy.typing import NDArray
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger

from rlhf.callbacks import CallbackLike, init_callback
from rlhf.learners._gradients import TrainingData, analytic_gradient, loss_and_gradients
from rlhf.learners._pair_statistics import training_data, training_targets
from rlhf.learners._second_order import fit_quasi_newton
from rlhf.learners._training import (
    AnalyticStep,
    AutogradStep,
    BestParameters,
    HostStep,
    Minibatches,
    OptimizerName,
    StepSettings,
    analytic_step,
    data_objective,
    make_optimizer,
    objective,
    resolve_device,
    silent_logger,
)
from rlhf.models import (
    BoltzmannScale,
    LinearScore,
    PairBatch,
    PreferenceData,
    PreferenceModel,
    ScoreModel,
    SegmentBatch,
    TabularScore,
)
from rlhf.persistence import atomic_folder, read_config, read_state_dict, write_folder
from rlhf.segments import Segments
from rlhf.types import MDPArrays, TabularMDP, as_tabular_mdp

__all__ = [
    "LEARNER_FORMAT_VERSION",
    "CallbackLike",
    "Features",
    "GradientMode",
    "PreferenceLearner",
    "ScoreT",
    "TrainingDefaults",
    "resolve_device",
]

Features = Literal["reward", "tabular"]
GradientMode = Literal["auto", "analytic", "autograd"]
ScoreT = TypeVar("ScoreT", bound=ScoreModel)

LEARNER_FORMAT_VERSION = 2


@dataclass(frozen=True)
class TrainingDefaults:
    """A learner's default optimisation settings (what ``None`` means for these arguments)."""

    learning_rate: float
    n_steps: int
    warmup_steps: int = 0


class PreferenceLearner(Generic[ScoreT]):
    """Common machinery of the learners (use a subclass).

    Args:
        mdp: any :class:`rlhf.types.TabularMDP`.
        beta: the Boltzmann scale β (a positive number, fixed) or ``"fit"`` (learned from ``beta_init``).
        beta_init: initial β when ``beta="fit"``.
        learning_rate: optimiser step size (Adam) / initial step (L-BFGS); ``None``: the class default
            (:meth:`training_defaults`).
        n_steps: optimisation steps per :meth:`learn` call; ``None``: the class default.
        optimizer: ``"adam"``, ``"lbfgs"`` (torch's; one iteration per step) or ``"quasi_newton"``
            (scipy L-BFGS-B to the full-batch optimum, ≤ ``n_steps`` iterations; ``_second_order``).
        batch_size: ``None`` for full batch (default), else pairs per step (fresh random batch each step).
        weight_decay: L2 penalty ``weight_decay · ‖θ‖² / 2`` on the score's parameters (0 by default).
        select_best: keep the parameters with the lowest full-batch training loss seen (full batch only).
        fit_reward: ``False`` freezes the score's parameters (e.g. to fit β alone under a known reward).
        seed: seeds a ``torch.Generator`` (initialisation, minibatches) and a NumPy generator (policy sets);
            ``None`` draws fresh entropy.
        device: ``"auto"`` (CUDA if available), ``"cpu"``, ``"cuda"``, or a ``torch.device``.
        logger: an SB3 ``Logger`` (e.g. ``configure(folder, ["stdout", "csv", "tensorboard"])``).
        verbose: 1 prints the logged values to stdout when no ``logger`` is given.
        log_interval: log every this many steps (and at the last step).
        warmup_steps: linear learning-rate warm-up over this many steps (``None``: the class default).
        num_threads: torch intra-op threads while :meth:`learn` runs (restored afterwards); ``None``
            leaves torch's setting. Each step is small, so one thread is fastest and avoids the
            oversubscription slow-down when several processes share the CPU.
        gradient: ``"auto"`` (hand-derived gradients with Adam where the model has them; on the CPU in
            NumPy for the low-dimensional models), ``"analytic"`` (the same, as torch ops) or ``"autograd"``.
    """

    model: PreferenceModel[ScoreT]

    def __init__(
        self,
        mdp: TabularMDP | MDPArrays,
        *,
        beta: float | Literal["fit"] = 1.0,
        beta_init: float = 1.0,
        learning_rate: float | None = None,
        n_steps: int | None = None,
        optimizer: OptimizerName = "adam",
        batch_size: int | None = None,
        weight_decay: float = 0.0,
        select_best: bool = True,
        fit_reward: bool = True,
        seed: int | None = 0,
        device: str | torch.device = "auto",
        logger: Logger | None = None,
        verbose: int = 0,
        log_interval: int = 100,
        num_threads: int | None = 1,
        warmup_steps: int | None = None,
        gradient: GradientMode = "auto",
    ) -> None:
        if optimizer not in ("adam", "lbfgs", "quasi_newton"):
            raise ValueError(f"optimizer: expected 'adam', 'lbfgs' or 'quasi_newton', got {optimizer!r}")
        if gradient not in ("auto", "analytic", "autograd"):
            raise ValueError(f"gradient: expected 'auto', 'analytic' or 'autograd', got {gradient!r}")
        if isinstance(beta, str):
            if beta != "fit":
                raise ValueError(f"beta: expected a positive number or 'fit', got {beta!r}")
            fit_beta, beta_value = True, float(beta_init)
        else:
            fit_beta, beta_value = False, float(beta)
        if not (beta_value > 0 and math.isfinite(beta_value)):
            raise ValueError(f"beta: expected a positive finite number, got {beta_value}")
        if batch_size is not None and batch_size < 1:
            raise ValueError(f"batch_size: expected None (full batch) or >= 1, got {batch_size}")
        if weight_decay < 0:
            raise ValueError(f"weight_decay: expected >= 0, got {weight_decay}")
        if log_interval < 1:
            raise ValueError(f"log_interval: expected >= 1, got {log_interval}")
        if num_threads is not None and num_threads < 1:
            raise ValueError(f"num_threads: expected None or >= 1, got {num_threads}")
        self.arrays = as_tabular_mdp(mdp)
        self.fit_beta = fit_beta
        self._beta_init = beta_value
        self._learning_rate, self._n_steps, self._warmup_steps = learning_rate, n_steps, warmup_steps
        self.optimizer_name: OptimizerName = optimizer
        self.batch_size = batch_size
        self.weight_decay = float(weight_decay)
        self.select_best = bool(select_best)
        self.fit_reward = bool(fit_reward)
        self.seed = seed
        self.log_interval = int(log_interval)
        self.num_threads = num_threads
        self.gradient: GradientMode = gradient
        self.verbose = int(verbose)
        self.device = resolve_device(device)
        self.generator = torch.Generator(device="cpu")
        if seed is None:
            self.generator.seed()
        else:
            self.generator.manual_seed(int(seed))
        self.np_rng = np.random.default_rng(seed)
        self.num_timesteps = 0
        self.n_updates = 0
        self.train_time_ = 0.0
        self.n_steps_done_ = 0
        self.final_loss_: float | None = None
        self.best_loss_: float | None = None
        self._logger = logger if logger is not None else silent_logger(self.verbose)

    # ------------------------------------------------------------------ the model
    @classmethod
    @abstractmethod
    def training_defaults(cls, score: ScoreModel | None = None) -> TrainingDefaults:
        """The default learning rate, step count and warm-up for a learner of this class on ``score``."""

    def _set_model(self, score: ScoreT) -> None:
        """Wrap ``score`` in the preference model and resolve the default settings for it."""
        defaults = self.training_defaults(score)
        lr = defaults.learning_rate if self._learning_rate is None else float(self._learning_rate)
        steps = defaults.n_steps if self._n_steps is None else int(self._n_steps)
        warm = defaults.warmup_steps if self._warmup_steps is None else int(self._warmup_steps)
        if not lr > 0:
            raise ValueError(f"learning_rate: expected > 0, got {lr}")
        if steps < 1:
            raise ValueError(f"n_steps: expected >= 1, got {steps}")
        if warm < 0:
            raise ValueError(f"warmup_steps: expected >= 0, got {warm}")
        self.learning_rate, self.n_steps, self.warmup_steps = lr, steps, warm
        scale = BoltzmannScale(self._beta_init, fit=self.fit_beta)
        self.model = PreferenceModel(score, scale).to(self.device)
        if not self.fit_reward:
            for param in self.model.score.parameters():
                param.requires_grad_(False)

    def _initial_values(
        self, init: NDArray[np.float64] | None, init_std: float, shape: tuple[int, ...]
    ) -> torch.Tensor:
        """Initial parameters: ``init`` if given, else ``init_std · N(0, 1)`` from the learner's generator."""
        if init_std < 0:
            raise ValueError(f"init_std: expected >= 0, got {init_std}")
        if init is not None:
            arr = np.asarray(init, dtype=np.float64)
            if arr.shape != shape:
                raise ValueError(f"init_params: expected shape {shape}, got {arr.shape}")
            return torch.tensor(np.array(arr))
        if init_std == 0:
            return torch.zeros(*shape, dtype=torch.float64)
        return init_std * torch.randn(*shape, generator=self.generator, dtype=torch.float64)

    def _build_reward_score(
        self, features: Features, init: NDArray[np.float64] | None, init_std: float
    ) -> LinearScore | TabularScore:
        """A linear (``"reward"``) or tabular score for this MDP, initialised from the learner's seed."""
        a = self.arrays
        if features == "reward":
            w = self._initial_values(init, init_std, (a.n_features,))
            return LinearScore(a.n_features, w, a.expected_features)
        if features == "tabular":
            t = self._initial_values(init, init_std, (a.n_states, a.n_actions))
            return TabularScore(a.n_states, a.n_actions, a.terminal_mask, t)
        raise ValueError(f"features: expected 'reward' or 'tabular', got {features!r}")

    @property
    def beta(self) -> float:
        """The Boltzmann scale β."""
        return float(self.model.scale().detach())

    @property
    def _host(self) -> bool | None:
        """Whether hand-derived steps may run in NumPy (:mod:`rlhf.learners._host_steps`); ``None``: autograd."""
        return None if self.gradient == "autograd" else self.gradient == "auto"

    def _trainable(self) -> list[torch.nn.Parameter]:
        return [p for p in self.model.parameters() if p.requires_grad]

    # ------------------------------------------------------------------ SB3-style plumbing
    @property
    def logger(self) -> Logger:
        return self._logger

    def set_logger(self, logger: Logger) -> None:
        """Use an SB3 ``Logger`` (e.g. ``stable_baselines3.common.logger.configure(folder, formats)``)."""
        self._logger = logger

    def get_env(self) -> None:
        """There is no environment (SB3 callbacks ask for one)."""
        return None

    def _init_callback(self, callback: CallbackLike) -> BaseCallback | None:
        return init_callback(self, callback)

    # ------------------------------------------------------------------ data
    def _pairs(self, dataset: PreferenceData) -> PairBatch:
        return PairBatch.from_dataset(dataset, self.arrays, self.device, self.model.score.uses_features)

    def _data(self, dataset: PreferenceData, fit: bool = False) -> TrainingData:
        """Sufficient statistics where the score reads them (for a fit: full batch, hand-derived), else pairs."""
        n = len(dataset.labels) if isinstance(dataset, PreferenceData) else 0
        fast = self._host is not None and self.optimizer_name in ("adam", "quasi_newton")
        wanted = not fit or (fast and (self.batch_size is None or self.batch_size >= n))
        return training_data(self.model.score, dataset, self.arrays, self.device, wanted)

    def _unlabelled(self, first: Segments, second: Segments) -> PairBatch:
        features = self.model.score.uses_features
        labels = torch.full((len(first),), 0.5, dtype=torch.float64, device=self.device)
        return PairBatch(
            SegmentBatch.from_segments(first, self.arrays, self.device, features),
            SegmentBatch.from_segments(second, self.arrays, self.device, features),
            labels,
        )

    # ------------------------------------------------------------------ training
    def learn(
        self,
        dataset: PreferenceData,
        callback: CallbackLike = None,
        n_steps: int | None = None,
        log_interval: int | None = None,
    ) -> PreferenceLearner[ScoreT]:
        """Fit the model to ``dataset`` by minimising Eq. 1 (continuing from the current parameters).

        Args:
            dataset: pairs ``first``, ``second`` (:class:`rlhf.segments.Segments`) and ``labels (N,)``
                ``= P(first ≻ second)`` (e.g. ``rlhf.datasets.PreferenceDataset``).
            callback: an SB3 ``BaseCallback`` (``_on_step`` returning ``False`` stops training), a list
                of them, or a function ``fn(locals, globals) -> bool``; ``locals`` holds ``self``,
                ``step``, ``loss_value`` (the pre-step loss of the step's batch) and ``logits``.
            n_steps: optimisation steps (default: the constructor's).
            log_interval: log every this many steps (default: the constructor's).

        Returns:
            ``self``.
        """
        steps = self.n_steps if n_steps is None else int(n_steps)
        interval = self.log_interval if log_interval is None else int(log_interval)
        if steps < 1 or interval < 1:
            raise ValueError(f"n_steps and log_interval must be >= 1, got {steps}, {interval}")
        params = self._trainable()
        if not params:
            raise ValueError("learn: nothing to fit (fit_reward=False and beta fixed)")
        pairs = self._data(dataset, fit=True)
        previous_threads = torch.get_num_threads()
        if self.num_threads is not None:
            torch.set_num_threads(self.num_threads)
        try:
            self._train(pairs, params, steps, interval, self._init_callback(callback))
        finally:
            torch.set_num_threads(previous_threads)
        return self

    def _step_settings(self) -> StepSettings:
        """The settings of this learner's hand-derived Adam steps."""
        return StepSettings(
            self.learning_rate, self.warmup_steps, self.weight_decay, self.fit_reward, self.fit_beta
        )

    def _make_step(
        self, pairs: TrainingData, params: list[torch.nn.Parameter]
    ) -> tuple[AnalyticStep | HostStep | AutogradStep, torch.optim.lr_scheduler.LambdaLR | None]:
        model = cast("PreferenceModel[ScoreModel]", self.model)
        vjp = None
        if (self.optimizer_name == "adam" and self._host is not None) or not isinstance(pairs, PairBatch):
            vjp = analytic_gradient(self.model.score, pairs)
        if vjp is not None:
            settings = self._step_settings()
            return analytic_step(model, pairs, vjp, params, host=bool(self._host), settings=settings), None
        assert isinstance(pairs, PairBatch)  # statistics exist only for hand-derived gradients
        opt, scheduler = make_optimizer(params, self.optimizer_name, self.learning_rate, self.warmup_steps)
        return AutogradStep(model, pairs, params, opt, self.weight_decay), scheduler

    def _train(
        self,
        pairs: TrainingData,
        params: list[torch.nn.Parameter],
        steps: int,
        interval: int,
        cb: BaseCallback | None,
    ) -> None:
        if cb is not None:
            cb.on_training_start({"self": self}, {})
        start = time.perf_counter()
        if self.optimizer_name == "quasi_newton":
            return self._fit_quasi_newton(pairs, params, steps, cb)
        n = len(pairs)
        full_batch = self.batch_size is None or self.batch_size >= n
        size = int(self.batch_size or n)
        batches = None if full_batch else Minibatches(n, size, self.generator, self.device)
        targets = training_targets(pairs)
        step_fn, scheduler = self._make_step(pairs, params)
        best = BestParameters(params, full_batch and self.select_best, self.device)
        step = 0
        for step in range(1, steps + 1):
            rows = None if batches is None else batches.next()
            loss_t, logits = step_fn(rows, best)
            if scheduler is not None:
                scheduler.step()
            self.num_timesteps += n if rows is None else int(rows.numel())
            self.n_updates += 1
            log_now = step % interval == 0 or step == steps
            loss_value = float(loss_t) if (cb is not None or log_now) else math.nan
            if log_now:
                self._record(loss_value, targets.subset(rows).accuracy(logits), time.perf_counter() - start)
            if cb is not None:
                logits = targets.subset(rows).per_pair(logits)
                cb.update_locals({"self": self, "step": step, "loss_value": loss_value, "logits": logits})
                if cb.on_step() is False:
                    break
        self._finish(pairs, params, best, full_batch)
        self.train_time_ = time.perf_counter() - start
        self.n_steps_done_ = step
        if cb is not None:
            cb.on_training_end()

    def _fit_quasi_newton(
        self, pairs: TrainingData, params: list[torch.nn.Parameter], steps: int, cb: BaseCallback | None
    ) -> None:
        """``optimizer="quasi_newton"``: one L-BFGS-B solve; ``n_updates`` counts its iterations."""
        start = time.perf_counter()
        model = cast("PreferenceModel[ScoreModel]", self.model)
        res = fit_quasi_newton(model, pairs, params, self._host is not None, max_iter=steps, weight_decay=self.weight_decay,
                               fit_score=self.fit_reward, fit_beta=self.fit_beta)  # fmt: skip
        self.num_timesteps += len(pairs) * res.n_evals
        self.n_updates += res.n_iter
        self.final_loss_ = self.best_loss_ = res.loss
        self.n_steps_done_, self.train_time_ = res.n_iter, time.perf_counter() - start
        targets = training_targets(pairs)
        with torch.no_grad():
            logits = data_objective(model, pairs, self.weight_decay, bool(self._host))[1]
        self._record(res.loss, targets.accuracy(logits), self.train_time_)
        if cb is not None:
            logits = targets.per_pair(logits)
            cb.update_locals({"self": self, "step": res.n_iter, "loss_value": res.loss, "logits": logits})
            cb.on_step()
            cb.on_training_end()

    def _finish(
        self, pairs: TrainingData, params: list[torch.nn.Parameter], best: BestParameters, full_batch: bool
    ) -> None:
        self.final_loss_ = self.best_loss_ = None
        if full_batch and self.select_best:
            model = cast("PreferenceModel[ScoreModel]", self.model)
            with torch.no_grad():
                final = float(data_objective(model, pairs, self.weight_decay, bool(self._host))[0])
            self.best_loss_ = min(float(best.loss), final)
            self.final_loss_ = best.restore_if_better(final, params)

    def _record(self, loss: float, accuracy: float, elapsed: float) -> None:
        log = self._logger
        log.record("train/loss", loss)
        log.record("train/accuracy", accuracy)
        log.record("train/beta", self.beta)
        log.record("train/n_updates", self.n_updates, exclude="tensorboard")
        log.record("time/time_elapsed", int(elapsed), exclude="tensorboard")
        log.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        log.dump(step=self.num_timesteps)

    # ------------------------------------------------------------------ evaluation
    def predict_proba(self, first: Segments, second: Segments) -> NDArray[np.float64]:
        """``(N,)``: the model's ``P(first ≻ second)`` (Eq. 8)."""
        pairs = self._unlabelled(first, second)
        with torch.no_grad():
            p = torch.sigmoid(self.model.logits(pairs))
        return p.cpu().numpy()

    def loss(self, dataset: PreferenceData) -> float:
        """Mean cross-entropy of Eq. 1 on ``dataset`` (log-sigmoid arithmetic, no clipping)."""
        model = cast("PreferenceModel[ScoreModel]", self.model)
        with torch.no_grad():
            return float(data_objective(model, self._data(dataset), 0.0, bool(self._host))[0])

    def accuracy(self, dataset: PreferenceData) -> float:
        """Fraction of non-tied labels (≠ 0.5) whose preferred segment the model prefers."""
        model = cast("PreferenceModel[ScoreModel]", self.model)
        data = self._data(dataset)
        with torch.no_grad():
            return training_targets(data).accuracy(data_objective(model, data, 0.0, bool(self._host))[1])

    def gradients(
        self, dataset: PreferenceData, method: Literal["analytic", "autograd"] = "autograd"
    ) -> tuple[float, list[NDArray[np.float64]]]:
        """The training objective on ``dataset`` (full batch) and its gradient for each trainable
        parameter, by autograd or by the hand-derived formulas the Adam fast path uses.

        Raises:
            ValueError: ``method="analytic"`` for a model without hand-derived gradients.
        """
        params = self._trainable()
        model = cast("PreferenceModel[ScoreModel]", self.model)
        if method == "autograd":
            loss, _ = objective(model, self._pairs(dataset), self.weight_decay)
            grads = torch.autograd.grad(loss, params)
            return float(loss.detach()), [g.detach().cpu().numpy() for g in grads]
        data = self._data(dataset)
        vjp = analytic_gradient(self.model.score, data)
        if vjp is None:
            raise ValueError(f"gradients: {type(self.model.score).__name__} has no hand-derived gradient")
        with torch.no_grad():
            loss2, _, grads2 = loss_and_gradients(
                model,
                vjp,
                training_targets(data),
                None,
                beta=None,
                weight_decay=self.weight_decay,
                fit_score=self.fit_reward,
                fit_beta=self.fit_beta,
            )
        return float(loss2), [g.cpu().numpy() for g in grads2]

    # ------------------------------------------------------------------ persistence
    def _config(self) -> dict[str, Any]:
        """The constructor arguments that rebuild this learner (JSON-able)."""
        return {
            "beta": "fit" if self.fit_beta else self._beta_init,
            "beta_init": self._beta_init,
            "learning_rate": self.learning_rate,
            "n_steps": self.n_steps,
            "optimizer": self.optimizer_name,
            "batch_size": self.batch_size,
            "weight_decay": self.weight_decay,
            "select_best": self.select_best,
            "fit_reward": self.fit_reward,
            "seed": self.seed,
            "log_interval": self.log_interval,
            "num_threads": self.num_threads,
            "warmup_steps": self.warmup_steps,
            "gradient": self.gradient,
        }

    def _write_parts(self, folder: Path) -> None:
        """Hook: write the learner's other saved parts into ``folder`` (e.g. its policy set)."""

    def save(self, path: str | Path) -> None:
        """Write the folder ``path``: ``config.json``, ``model.pt`` (a ``state_dict``) and any parts."""
        a = self.arrays
        config = {
            "class": type(self).__name__,
            "format_version": LEARNER_FORMAT_VERSION,
            "n_states": a.n_states,
            "n_actions": a.n_actions,
            "n_features": a.n_features,
            "score_model": type(self.model.score).__name__,
            "num_timesteps": self.num_timesteps,
            "n_updates": self.n_updates,
            "params": self._config(),
        }
        with atomic_folder(path) as folder:
            self._write_parts(folder)
            write_folder(folder, config, state_dict=self.model.state_dict())

    @classmethod
    def _from_config(
        cls, mdp: TabularMDP | MDPArrays, params: dict[str, Any], path: Path, device: str | torch.device
    ) -> PreferenceLearner[Any]:
        return cls(mdp, device=device, **params)

    @classmethod
    def load(
        cls, path: str | Path, mdp: TabularMDP | MDPArrays, device: str | torch.device = "auto"
    ) -> PreferenceLearner[Any]:
        """Load a learner written by :meth:`save` for ``mdp`` (the MDP it was trained on).

        ``PreferenceLearner.load`` dispatches on the saved class; ``Subclass.load`` refuses another one.

        Raises:
            ValueError: a missing, corrupt or hostile file, another class, or another MDP.
        """
        path = Path(path)
        classes = {c.__name__: c for c in _learner_classes()}
        kinds = [name for name, c in classes.items() if issubclass(c, cls)]
        config = read_config(path, kinds, LEARNER_FORMAT_VERSION)
        target = classes[config["class"]]
        params = config.get("params")
        if not isinstance(params, dict):
            raise ValueError(f"{path}: config has no 'params' object")
        try:
            learner = target._from_config(mdp, dict(params), path, device)
        except TypeError as e:
            raise ValueError(f"{path}: the saved params do not fit {target.__name__} ({e})") from None
        a = learner.arrays
        saved = (config.get("n_states"), config.get("n_actions"), config.get("n_features"))
        if saved != (a.n_states, a.n_actions, a.n_features):
            raise ValueError(
                f"{path}: saved for an MDP with (S, A, K) = {saved}, got {(a.n_states, a.n_actions, a.n_features)}"
            )
        state = read_state_dict(path, learner.device)
        current = learner.model.state_dict()
        if set(state) != set(current) or any(state[k].shape != current[k].shape for k in state):
            raise ValueError(
                f"{path}: the state_dict does not match a {target.__name__} with a {config.get('score_model')}"
            )
        for name, buffer in learner.model.named_buffers():
            if name in state and not torch.equal(state[name].cpu(), buffer.cpu()):
                raise ValueError(f"{path}: saved for an MDP with other terminal states ({name} differs)")
        learner.model.load_state_dict(state)
        learner.num_timesteps = int(config.get("num_timesteps", 0))
        learner.n_updates = int(config.get("n_updates", 0))
        return learner


def _learner_classes() -> list[type[PreferenceLearner[Any]]]:
    out: list[type[PreferenceLearner[Any]]] = []
    todo: list[type[PreferenceLearner[Any]]] = [cast("type[PreferenceLearner[Any]]", PreferenceLearner)]
    while todo:
        for sub in todo.pop().__subclasses__():
            out.append(sub)
            todo.append(sub)
    return out
