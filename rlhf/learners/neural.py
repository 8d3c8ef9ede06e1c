"""Neural learners of r̂ and Â* from rollout preferences — no tabular MDP needed (issue 10; SPEC §2–§4).

==============================  =====================================================  =========================
learner                         score model                                            reading
==============================  =====================================================  =========================
:class:`NeuralRewardLearner`     MLP ``r̂(o, a)`` under partial return (Eq. 2)           a reward for RL
:class:`NeuralAdvantageLearner`  the same MLP fitted to regret preferences → ``Â*(o, a)``  :meth:`~NeuralAdvantageLearner.greedy_policy` (§7)
:class:`NeuralRegretLearner`     r̂ with a Bellman-consistent Q-network (regret, Eq. 3, 5)  a reward for RL; greedy Q
==============================  =====================================================  =========================

All take any Gymnasium ``Box`` or ``Discrete`` observation space (:class:`~rlhf.models.rollout_batch.ObservationEncoder`)
and a ``Discrete`` action space (one output head per action), and learn from a
:class:`~rlhf.rollouts.RolloutPreferences`: minibatch Adam over epochs, early stopping on a held-out
split (the parameters with the lowest held-out loss are kept), an ensemble of ``n_members`` members
(each on its own bootstrap resample of the pairs), ``device="auto"``, one explicit ``seed`` (a
``torch.Generator``: initial weights, split, minibatches, bootstrap; nothing global), an SB3 ``Logger``.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TypeVar, cast

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from stable_baselines3.common.logger import HumanOutputFormat, KVWriter, Logger
from torch.optim.adam import adam as adam_update

from rlhf.learners.base import resolve_device
from rlhf.learners.neural_state import load_checked_state, restore_generator, training_record
from rlhf.models import MLPScore, ScoreModel
from rlhf.models.neural import ActionHeads, BellmanRegretScore, PackedPairs, PackedScores, ScoreEnsemble
from rlhf.models.rollout_batch import ObservationEncoder, rollout_pairs
from rlhf.persistence import (
    ARRAYS_FILE,
    STATE_FILE,
    atomic_folder,
    read_arrays,
    read_config,
    read_state_dict,
    space_config,
    space_from_config,
    write_folder,
)
from rlhf.rollouts import RolloutPreferences

__all__ = [
    "NEURAL_FORMAT_VERSION",
    "GreedyActionPolicy",
    "NeuralAdvantageLearner",
    "NeuralLearner",
    "NeuralRegretLearner",
    "NeuralRewardLearner",
    "discrete_actions",
]


def discrete_actions(space: gym.Space[Any], where: str = "action_space") -> int:
    """``A`` of a ``Discrete`` action space.

    Raises:
        ValueError: any other action space (one line, with what works instead).
    """
    if isinstance(space, gym.spaces.Discrete):
        return int(space.n)
    raise ValueError(
        f"{where}: expected a Discrete action space (greedy Â* and the neural learners have one output "
        f"head per action), got {space}; for continuous actions learn r̂ with a model of (o, a) and "
        "train SAC or PPO on it, or discretise the actions"
    )


LearnerT = TypeVar("LearnerT", bound="NeuralLearner")

NEURAL_FORMAT_VERSION = 1
"""Version of the neural learners' saved folders (:meth:`NeuralLearner.save`)."""
_SAVED_STATE = ("num_timesteps", "epochs_done_", "best_epoch_", "train_time_", "pair_epochs_per_second_")


class _Adam:
    """Adam (betas 0.9, 0.999, eps 1e-8) by ``torch.optim.adam.adam``, the function ``Adam.step`` runs,
    on moments kept here: constructing ``torch.optim.Adam`` imports TorchDynamo (seconds of CPU on a
    loaded machine, more than a small fit costs; see :mod:`rlhf.learners._training`)."""

    def __init__(self, params: Sequence[torch.nn.Parameter], lr: float) -> None:
        self.params: list[torch.Tensor] = [p for p in params if p.requires_grad]
        self.lr = lr
        self.exp_avgs = [torch.zeros_like(p) for p in self.params]
        self.exp_avg_sqs = [torch.zeros_like(p) for p in self.params]
        self.steps = [torch.zeros((), dtype=torch.float32, device=p.device) for p in self.params]
        self.fused = all(p.device.type in ("cpu", "cuda") for p in self.params)

    def step(self, grads: Sequence[torch.Tensor]) -> None:
        """One update of ``params`` by ``grads`` (one per parameter, in order)."""
        with torch.no_grad():
            adam_update(
                self.params,
                list(grads),
                self.exp_avgs,
                self.exp_avg_sqs,
                [],
                self.steps,
                foreach=None if self.fused else True,
                fused=self.fused or None,
                amsgrad=False,
                beta1=0.9,
                beta2=0.999,
                lr=self.lr,
                weight_decay=0.0,
                eps=1e-8,
                maximize=False,
            )


def _logger(verbose: int) -> Logger:
    formats: list[KVWriter] = [HumanOutputFormat(sys.stdout)] if verbose >= 1 else []
    return Logger(folder=None, output_formats=formats)


class NeuralLearner:
    """The training machinery of the neural learners (use a subclass).

    Args:
        observation_space: the env's observation space (``Box`` or ``Discrete``).
        action_space: the env's action space (``Discrete``).
        hidden_sizes: hidden widths of the MLP(s).
        fourier_features: ``F`` > 0 adds fixed Fourier features ``sin/cos(π k x)``, ``k ≤ F``, of a
            ``Box`` observation (:class:`~rlhf.models.rollout_batch.ObservationEncoder`).
        n_members: ensemble size ``k`` (1 = a single model).
        bootstrap: with ``k > 1``, weight each member's pairs by Poisson(1) draws (a bootstrap resample).
        beta: the Boltzmann scale β of the preference model (fixed).
        learning_rate: Adam's step size.
        batch_size: pairs per minibatch.
        n_epochs: most passes over the training pairs.
        validation_fraction: share of pairs held out for early stopping (0: none; train ``n_epochs``).
        patience: stop after this many epochs without a lower held-out loss.
        weight_decay: L2 penalty ``weight_decay · ‖θ‖² / 2``.
        seed: seeds everything random in the learner.
        device: ``"auto"`` (CUDA if available), ``"cpu"``, ``"cuda"``, or a ``torch.device``.
        logger: an SB3 ``Logger`` (``train/loss``, ``val/loss``, ``val/accuracy`` per epoch).
        verbose: 1 prints the logged values when no ``logger`` is given.
        num_threads: torch intra-op threads while :meth:`learn` runs (default 1: small steps are fastest on one thread, and several threads on a shared CPU slow down badly; ``None``: torch's setting).
    """

    model: ScoreModel

    def __init__(
        self,
        observation_space: gym.Space[Any],
        action_space: gym.Space[Any],
        *,
        hidden_sizes: Sequence[int] = (64, 64),
        fourier_features: int = 0,
        n_members: int = 1,
        bootstrap: bool = True,
        beta: float = 1.0,
        learning_rate: float = 1e-3,
        batch_size: int = 256,
        n_epochs: int = 200,
        validation_fraction: float = 0.1,
        patience: int = 10,
        weight_decay: float = 0.0,
        seed: int = 0,
        device: str | torch.device = "auto",
        logger: Logger | None = None,
        verbose: int = 0,
        num_threads: int | None = 1,
    ) -> None:
        checks: dict[str, tuple[object, bool, str]] = {
            "n_members": (n_members, n_members >= 1, ">= 1"),
            "beta": (beta, beta > 0 and math.isfinite(beta), "a positive finite number"),
            "learning_rate": (learning_rate, learning_rate > 0, "> 0"),
            "batch_size": (batch_size, batch_size >= 1, ">= 1"),
            "n_epochs": (n_epochs, n_epochs >= 1, ">= 1"),
            "validation_fraction": (validation_fraction, 0 <= validation_fraction < 1, "in [0, 1)"),
            "patience": (patience, patience >= 1, ">= 1"),
            "weight_decay": (weight_decay, weight_decay >= 0, ">= 0"),
        }
        for name, (value, ok, expected) in checks.items():
            if not ok:
                raise ValueError(f"{name}: expected {expected}, got {value!r}")
        if num_threads is not None and num_threads < 1:
            raise ValueError(f"num_threads: expected None or >= 1, got {num_threads}")
        self.encoder = ObservationEncoder.from_space(observation_space, fourier_features)
        self.n_actions = discrete_actions(action_space)
        self.observation_space, self.action_space = observation_space, action_space
        self.fourier_features = int(fourier_features)
        self.hidden_sizes = tuple(int(h) for h in hidden_sizes)
        self.n_members, self.bootstrap, self.beta = int(n_members), bool(bootstrap), float(beta)
        self.learning_rate, self.batch_size, self.n_epochs = (
            float(learning_rate),
            int(batch_size),
            int(n_epochs),
        )
        self.validation_fraction, self.patience = float(validation_fraction), int(patience)
        self.weight_decay, self.seed, self.num_threads = float(weight_decay), int(seed), num_threads
        self.device = resolve_device(device)
        self.generator = torch.Generator().manual_seed(int(seed))
        self._logger = logger if logger is not None else _logger(verbose)
        members = [self._build_member() for _ in range(self.n_members)]
        model: ScoreModel = members[0] if self.n_members == 1 else ScoreEnsemble(members)
        self.model = model.to(self.device)
        self.num_timesteps = 0
        self.epochs_done_ = 0
        self.best_epoch_ = 0
        self.train_time_ = 0.0
        self.best_val_loss_: float | None = None
        self.pair_epochs_per_second_ = 0.0
        self.history_: list[dict[str, float]] = []

    def _build_member(self) -> ScoreModel:
        return MLPScore(
            self.encoder.dim, self.n_actions, self.hidden_sizes, generator=self.generator, dtype=torch.float32
        )

    @property
    def logger(self) -> Logger:
        return self._logger

    def set_logger(self, logger: Logger) -> None:
        self._logger = logger

    # ------------------------------------------------------------------ training
    def _split(self, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        perm = torch.randperm(n, generator=self.generator)
        n_val = round(self.validation_fraction * n) if n > 1 else 0
        n_val = min(n_val, n - 1)
        return perm[n_val:].to(self.device), perm[:n_val].to(self.device)

    def _packed(self) -> PackedScores:
        if not isinstance(self.model, PackedScores):
            raise TypeError(f"{type(self).__name__}: its model does not score PackedPairs")
        return self.model

    def _loss(
        self, scorer: PackedScores, pairs: PackedPairs, weights: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean member cross-entropy + penalty + L2, mean logits (N,) detached)."""
        diffs, penalty = scorer.packed_member_differences(pairs)
        logits = self.beta * diffs
        labels = pairs.labels.expand_as(logits)
        loss = F.binary_cross_entropy_with_logits(logits, labels, weight=weights) + penalty
        if self.weight_decay:
            loss = loss + 0.5 * self.weight_decay * sum((p**2).sum() for p in self.model.parameters())
        return loss, logits.detach().mean(dim=0)

    def _evaluate(self, pairs: PackedPairs, chunk: int = 65_536) -> tuple[float, float]:
        """(objective, accuracy on non-tied labels) of ``pairs``, without gradients."""
        total, correct, decided = 0.0, 0, 0
        scorer = self._packed()
        with torch.no_grad():
            for lo in range(0, len(pairs), chunk):
                part = pairs.rows(torch.arange(lo, min(lo + chunk, len(pairs)), device=self.device))
                loss, logits = self._loss(scorer, part, None)
                total += float(loss) * len(part)
                mask = part.labels != 0.5
                correct += int(((logits > 0) == (part.labels > 0.5))[mask].sum())
                decided += int(mask.sum())
        return total / len(pairs), correct / decided if decided else math.nan

    def _pack(self, prefs: RolloutPreferences) -> PackedPairs:
        return PackedPairs.from_pairs(rollout_pairs(prefs, self.encoder, self.device))

    def learn(self: LearnerT, prefs: RolloutPreferences) -> LearnerT:
        """Fit the model to ``prefs`` (continuing from the current parameters); returns ``self``."""
        pairs = self._pack(prefs)
        previous = torch.get_num_threads()
        if self.num_threads is not None:
            torch.set_num_threads(self.num_threads)
        try:
            self._train(pairs)
        finally:
            torch.set_num_threads(previous)
        return self

    def _train(self, pairs: PackedPairs) -> None:
        train_rows, val_rows = self._split(len(pairs))
        train, val = pairs.rows(train_rows), (pairs.rows(val_rows) if val_rows.numel() else None)
        n, k = len(train), self.n_members
        weights = None
        if k > 1 and self.bootstrap:
            rates = torch.ones(k, n, dtype=torch.float64)
            weights = torch.poisson(rates, generator=self.generator).to(self.device)
        scorer = self._packed()
        opt = _Adam(list(self.model.parameters()), self.learning_rate)
        best_state, best_loss, stale = None, math.inf, 0
        start = time.perf_counter()
        for epoch in range(1, self.n_epochs + 1):
            perm = torch.randperm(n, generator=self.generator).to(self.device)
            running = torch.zeros((), dtype=torch.float64, device=self.device)
            for lo in range(0, n, self.batch_size):
                rows = perm[lo : lo + self.batch_size]
                loss, _ = self._loss(scorer, train.rows(rows), None if weights is None else weights[:, rows])
                opt.step(torch.autograd.grad(loss, opt.params))
                running += loss.detach() * rows.numel()
            self.num_timesteps += n
            record = {"epoch": float(epoch), "train_loss": float(running) / n}
            if val is not None:
                record["val_loss"], record["val_accuracy"] = self._evaluate(val)
            self.history_.append(record)
            self._log(record, time.perf_counter() - start)
            self.epochs_done_ = epoch
            if val is None:
                continue
            if record["val_loss"] < best_loss - 1e-7:
                best_loss, stale, self.best_epoch_ = record["val_loss"], 0, epoch
                best_state = {key: v.detach().clone() for key, v in self.model.state_dict().items()}
            else:
                stale += 1
                if stale >= self.patience:
                    break
        self.train_time_ = time.perf_counter() - start
        self.pair_epochs_per_second_ = n * self.epochs_done_ / max(self.train_time_, 1e-9)
        if best_state is not None:
            self.model.load_state_dict(best_state)
            self.best_val_loss_ = best_loss

    def _log(self, record: dict[str, float], elapsed: float) -> None:
        log = self._logger
        log.record("train/loss", record["train_loss"])
        if "val_loss" in record:
            log.record("val/loss", record["val_loss"])
            log.record("val/accuracy", record["val_accuracy"])
        log.record("time/time_elapsed", int(elapsed), exclude="tensorboard")
        log.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        log.dump(step=int(record["epoch"]))

    # ------------------------------------------------------------------ reading the model
    def _heads(self) -> ActionHeads:
        return cast("ActionHeads", self.model)

    def action_values(self, observations: Any) -> NDArray[np.float64]:
        """``(n, A)``: the model's per-action output for raw observations ``(n, *obs_shape)`` (the
        ensemble's mean): r̂(o, ·) for the reward learners, Â*(o, ·) for the advantage learner."""
        with torch.no_grad():
            out = self._heads().action_scores(self.encoder.tensor(observations, self.device))
        return out.to(torch.float64).cpu().numpy()

    def action_value_std(self, observations: Any) -> NDArray[np.float64]:
        """``(n, A)``: the ensemble members' standard deviation (0 for a single model)."""
        if not isinstance(self.model, ScoreEnsemble):
            return np.zeros((*np.shape(self.encoder.encode(observations))[:-1], self.n_actions))
        with torch.no_grad():
            each = self.model.member_action_scores(self.encoder.tensor(observations, self.device))
        return each.std(dim=0, unbiased=False).to(torch.float64).cpu().numpy()

    def predict_proba(self, prefs: RolloutPreferences) -> NDArray[np.float64]:
        """``(N,)``: the model's ``P(first ≻ second)`` (Eq. 8) for the pairs of ``prefs`` (labels unused)."""
        pairs = self._pack(prefs)
        with torch.no_grad():
            diffs, _ = self._packed().packed_member_differences(pairs)
        return torch.sigmoid(self.beta * diffs.mean(dim=0)).cpu().numpy()

    # ------------------------------------------------------------------ persistence
    def _params(self) -> dict[str, Any]:
        """The constructor's keyword arguments that rebuild this learner (JSON-able)."""
        return {
            "hidden_sizes": list(self.hidden_sizes),
            "fourier_features": self.fourier_features,
            "n_members": self.n_members,
            "bootstrap": self.bootstrap,
            "beta": self.beta,
            "learning_rate": self.learning_rate,
            "batch_size": self.batch_size,
            "n_epochs": self.n_epochs,
            "validation_fraction": self.validation_fraction,
            "patience": self.patience,
            "weight_decay": self.weight_decay,
            "seed": self.seed,
            "num_threads": self.num_threads,
        }

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the folder ``path`` (:mod:`rlhf.persistence`): ``config.json`` (class, version, spaces,
        settings, training record), ``model.pt`` (the ``state_dict``, ensemble members included) and
        ``arrays.npz`` (the spaces' bounds and the random generator's state, so a loaded learner's next
        :meth:`learn` draws what this one's would). Returns ``path``."""
        obs_desc, obs_arrays = space_config(self.observation_space, "observation_space")
        act_desc, act_arrays = space_config(self.action_space, "action_space")
        config = {
            "class": type(self).__name__,
            "format_version": NEURAL_FORMAT_VERSION,
            "observation_space": obs_desc,
            "action_space": act_desc,
            "params": self._params(),
            "state": {name: getattr(self, name) for name in _SAVED_STATE}
            | {
                "best_val_loss_": self.best_val_loss_,
                # JSON has no NaN (e.g. val_accuracy when every held-out label is a tie): null
                "history_": [
                    {k: v if math.isfinite(v) else None for k, v in h.items()} for h in self.history_
                ],
            },
        }
        arrays = {**obs_arrays, **act_arrays, "generator_state": self.generator.get_state().numpy()}
        with atomic_folder(path) as folder:
            write_folder(folder, config, arrays, self.model.state_dict())
        return Path(path)

    @classmethod
    def load(
        cls: type[LearnerT],
        path: str | os.PathLike[str],
        device: str | torch.device = "auto",
        logger: Logger | None = None,
    ) -> LearnerT:
        """A learner written by :meth:`save`. ``NeuralLearner.load`` takes any of the neural learners
        (the saved class decides); ``NeuralRegretLearner.load`` refuses another class.

        Raises:
            ValueError: one line naming the file, for a missing, corrupt or hostile folder: another
                class or format version, settings the constructor refuses, a ``state_dict`` whose names,
                shapes or dtypes do not fit the saved settings or that holds non-finite numbers, a
                pickle anywhere (``model.pt`` is read with ``torch.load(weights_only=True)``, the
                arrays with ``allow_pickle=False``).
        """
        path = Path(path)
        classes = {c.__name__: c for c in _neural_classes() if issubclass(c, cls)}
        config = read_config(path, sorted(classes), NEURAL_FORMAT_VERSION)
        params, state = config.get("params"), config.get("state")
        if not isinstance(params, dict) or not isinstance(state, dict):
            raise ValueError(f"{path / 'config.json'}: expected 'params' and 'state' objects")
        spaces_names = ("observation_space", "action_space")
        boxes = [
            n for n in spaces_names if isinstance(config.get(n), dict) and config[n].get("type") == "Box"
        ]
        arrays = read_arrays(path, ["generator_state", *(f"{n}_{b}" for n in boxes for b in ("low", "high"))])
        where = str(path / "config.json")
        spaces = [space_from_config(config.get(n), arrays, n, where) for n in spaces_names]
        target = classes[config["class"]]
        try:
            learner = target(*spaces, device=device, logger=logger, **params)
        except (TypeError, ValueError) as e:
            first = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise ValueError(f"{where}: the saved params do not fit {target.__name__} ({first})") from None
        load_checked_state(learner.model, read_state_dict(path, learner.device), path / STATE_FILE)
        for name, value in training_record(state, _SAVED_STATE, where).items():
            setattr(learner, name, value)
        restore_generator(learner.generator, arrays["generator_state"], str(path / ARRAYS_FILE))
        return learner


def _neural_classes() -> list[type[NeuralLearner]]:
    out: list[type[NeuralLearner]] = [NeuralLearner]
    todo = [NeuralLearner]
    while todo:
        for sub in todo.pop().__subclasses__():
            out.append(sub)
            todo.append(sub)
    return out


class NeuralRewardLearner(NeuralLearner):
    """r̂ under the partial-return model (Eq. 2): ``g(o, a) = r̂(o, a)``, an MLP with one head per action
    (imitation's setting). Its reward: :meth:`action_values` (``rlhf.wrappers.ActionValueReward``)."""


class NeuralAdvantageLearner(NeuralLearner):
    """Â* with the partial-return form (SPEC §4): the same MLP fitted to regret preferences explains
    them as ``Σ_t Â*(o_t, a_t)``, so it learns an optimal advantage, not a reward. Its behaviour is
    :meth:`greedy_policy` (``argmax_a Â*(o, a)``, no RL, thesis §7)."""

    def greedy_policy(self) -> GreedyActionPolicy:
        """``argmax_a Â*(o, a)`` with SB3's ``predict`` contract."""
        return GreedyActionPolicy(self)


class NeuralRegretLearner(NeuralLearner):
    """r̂ under the regret model without a transition matrix (:class:`~rlhf.models.neural.BellmanRegretScore`).

    Args:
        gamma: discount of Ṽ* and of the Bellman penalty.
        temperature: τ of the soft maximum in ``Ṽ*(s) = max_a Q(s, a)`` (0 = hard max).
        consistency_weight: weight of the Bellman penalty.
        **kwargs: see :class:`NeuralLearner`.
    """

    def __init__(
        self,
        observation_space: gym.Space[Any],
        action_space: gym.Space[Any],
        *,
        gamma: float = 0.99,
        temperature: float = 0.0,
        consistency_weight: float = 1.0,
        **kwargs: Any,
    ) -> None:
        self.gamma, self.temperature = float(gamma), float(temperature)
        self.consistency_weight = float(consistency_weight)
        super().__init__(observation_space, action_space, **kwargs)

    def _build_member(self) -> ScoreModel:
        return BellmanRegretScore(
            self.encoder.dim,
            self.n_actions,
            self.hidden_sizes,
            gamma=self.gamma,
            temperature=self.temperature,
            consistency_weight=self.consistency_weight,
            generator=self.generator,
        )

    def _params(self) -> dict[str, Any]:
        return {
            **super()._params(),
            "gamma": self.gamma,
            "temperature": self.temperature,
            "consistency_weight": self.consistency_weight,
        }

    def q_values(self, observations: Any) -> NDArray[np.float64]:
        """``(n, A)``: the learned ``Q ≈ Q*_r̂`` (mean over members)."""
        members = self.model.members if isinstance(self.model, ScoreEnsemble) else [self.model]
        x = self.encoder.tensor(observations, self.device)
        with torch.no_grad():
            q = torch.stack([cast("BellmanRegretScore", m).q_values(x) for m in members]).mean(dim=0)
        return q.to(torch.float64).cpu().numpy()

    def greedy_q_policy(self) -> GreedyActionPolicy:
        """``argmax_a Q(o, a)``: the policy the learned ``Q*_r̂`` implies (no further RL)."""
        return GreedyActionPolicy(self, values=self.q_values)


class GreedyActionPolicy:
    """``argmax_a f(o, a)`` of a neural learner's per-action values, with SB3's ``predict`` contract
    (``stable_baselines3.common.evaluation.evaluate_policy`` and :func:`rlhf.rollouts.project_policy`
    accept it). A single observation gives an action of shape ``()``, a batch ``(n,)``; ties go to
    the first action; ``deterministic`` is ignored (the policy is deterministic).

    Args:
        learner: the learner (its encoder says what one observation looks like).
        values: ``observations (n, *shape) -> (n, A)``; default ``learner.action_values``.
    """

    def __init__(self, learner: NeuralLearner, values: Any = None) -> None:
        self.learner = learner
        self.values = learner.action_values if values is None else values
        self.observation_shape = learner.encoder.shape

    def predict(
        self,
        observation: Any,
        state: tuple[NDArray[Any], ...] | None = None,
        episode_start: NDArray[Any] | None = None,
        deterministic: bool = False,
    ) -> tuple[NDArray[np.int64], tuple[NDArray[Any], ...] | None]:
        obs = np.asarray(observation)
        single = obs.shape == self.observation_shape
        batch = obs[None] if single else obs
        actions = np.argmax(np.asarray(self.values(batch)), axis=-1).astype(np.int64)
        return (actions.reshape(()) if single else actions), state

    @classmethod
    def load(cls, path: str | os.PathLike[str], device: str | torch.device = "auto") -> GreedyActionPolicy:
        """``argmax_a Â*(o, a)`` of a :class:`NeuralAdvantageLearner` saved at ``path`` (the same as
        ``NeuralAdvantageLearner.load(path).greedy_policy()``).

        Raises:
            ValueError: as :meth:`NeuralLearner.load`; a folder of another learner class.
        """
        return NeuralAdvantageLearner.load(path, device=device).greedy_policy()
