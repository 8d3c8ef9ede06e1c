"""One *advantage cell* of the Â* experiments (thesis §7: Figs. 8–10, §7.3).

An advantage cell learns Â* (a free ``(S, A)`` table, partial-return form,
:class:`rlhf.learners.AdvantageLearner`) from regret-labelled preferences on one MDP and scores its
three uses (greedy Â*, Â* as reward, shifted Â* as reward; :mod:`rlhf.experiments.advantage`). The
``absorbing`` and ``advantage-vs-reward`` experiments run the same cell function, so a cell with
absorbing transitions included is the same work in both; ``shaping`` learns its Â* reward with
:func:`learn_advantage_table` on the same cells.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from rlhf.experiments.advantage import ADVANTAGE_USES, max_advantage, score_advantage
from rlhf.experiments.domain import ExperimentDomain, build_mdp, evaluator_for
from rlhf.experiments.seeds import dataset_seed, stable_seed
from rlhf.experiments.sweep import LABEL_KINDS, check_sizes_and_labels
from rlhf.labelers import make_synthetic_dataset
from rlhf.learners import AdvantageLearner

__all__ = [
    "ADVANTAGE_CELL_VERSION",
    "AdvantageLearnerSettings",
    "AdvantageSettings",
    "advantage_cell",
    "advantage_cells",
    "advantage_compute_seconds",
    "check_gamma",
    "learn_advantage_table",
    "run_advantage_cell",
]

ADVANTAGE_CELL_VERSION = 2
"""Bump when the meaning of an advantage cell changes, so old records are not reused.

Version 2 stores the learner's resolved hyper-parameters in the cell (version 1 stored ``None`` for
"the learner's default", so cells computed before and after a change of those defaults shared keys)."""


def check_gamma(gamma: float) -> float:
    """A discount in (0, 1) (the labels' A* and the evaluation)."""
    if not 0.0 < gamma < 1.0:
        raise ValueError(f"gamma: expected a discount in (0, 1), got {gamma}")
    return float(gamma)


@dataclass(frozen=True)
class AdvantageLearnerSettings:
    """The Â* learner's hyper-parameters, all explicit (JSON-able through :meth:`as_dict`).

    Cells carry these values, so a later change of :class:`~rlhf.learners.AdvantageLearner`'s
    defaults gives new cell keys instead of silently mixing results of two learners in one run folder.
    """

    learning_rate: float
    n_steps: int
    init_std: float = 0.0
    optimizer: Literal["adam", "lbfgs"] = "adam"
    select_best: bool = True

    def __post_init__(self) -> None:
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate: expected a positive step size, got {self.learning_rate}")
        if self.n_steps < 1:
            raise ValueError(f"n_steps: expected at least 1 step, got {self.n_steps}")

    @classmethod
    def resolve(
        cls, n_steps: int | None = None, learning_rate: float | None = None
    ) -> AdvantageLearnerSettings:
        """``None`` → :meth:`AdvantageLearner.training_defaults <rlhf.learners.AdvantageLearner.training_defaults>`."""
        defaults = AdvantageLearner.training_defaults()
        return cls(
            learning_rate=float(defaults.learning_rate if learning_rate is None else learning_rate),
            n_steps=int(defaults.n_steps if n_steps is None else n_steps),
        )

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class AdvantageSettings:
    """The grid of an Â* experiment (validated; ``sizes`` sorted and deduplicated).

    Attributes:
        sizes: dataset sizes (numbers of preference pairs).
        labels: kinds of synthetic regret labels.
        learner: the Â* learner's settings.
        gamma: discount of the labels' A* and of the evaluation, in (0, 1).
        seed: the seed of every dataset draw and learner initialisation (with MDP, size, labels).
        device: torch device of the learner.
    """

    sizes: tuple[int, ...]
    labels: tuple[Literal["noiseless", "stochastic"], ...]
    learner: AdvantageLearnerSettings
    gamma: float = 0.999
    seed: int = 0
    device: str = "auto"

    def __post_init__(self) -> None:
        object.__setattr__(self, "sizes", check_sizes_and_labels(self.sizes, self.labels))
        check_gamma(self.gamma)


def advantage_cell(
    spec: Mapping[str, Any],
    size: int,
    labels: str,
    include_absorbing: bool,
    *,
    seed: int,
    gamma: float,
    learner: AdvantageLearnerSettings,
    device: str,
) -> dict[str, Any]:
    """The JSON-able cell :func:`run_advantage_cell` runs."""
    return {
        "experiment": "advantage",
        "version": ADVANTAGE_CELL_VERSION,
        "mdp": dict(spec),
        "size": int(size),
        "labels": labels,
        "include_absorbing": bool(include_absorbing),
        "seed": int(seed),
        "gamma": float(gamma),
        "learner": learner.as_dict(),
        "device": device,
    }


def advantage_cells(
    settings: AdvantageSettings, specs: Sequence[Mapping[str, Any]], arms: Sequence[bool]
) -> list[dict[str, Any]]:
    """Every (MDP, size, labels, include_absorbing in ``arms``) cell, in that nesting order."""
    return [
        advantage_cell(
            spec,
            size,
            kind,
            include,
            seed=settings.seed,
            gamma=settings.gamma,
            learner=settings.learner,
            device=settings.device,
        )
        for spec in specs
        for size in settings.sizes
        for kind in settings.labels
        for include in arms
    ]


def learn_advantage_table(
    cell: Mapping[str, Any], domain: ExperimentDomain
) -> tuple[NDArray[np.float64], dict[str, Any]]:
    """Draw ``cell["size"]`` regret-labelled pairs on the cell's MDP and learn Â* from them.

    ``cell`` is an :func:`advantage_cell`. The dataset seed depends on (MDP, size, labels, seed) only
    and the learner's initialisation on (MDP, size, labels, seed) too, so the with/without-absorbing
    arms of one MDP and size share both; they differ only in whether segments with transitions from
    the absorbing state are resampled.

    Returns:
        ``(table (S, A), info)`` with JSON-able facts of the fit: dataset and train seconds, the
        fraction of pairs with an absorbing transition, and the learner's ``final_loss`` /
        ``best_loss`` (Eq. 1 on the training set) and steps done.
    """
    spec, size, labels, seed = cell["mdp"], int(cell["size"]), str(cell["labels"]), int(cell["seed"])
    if labels not in LABEL_KINDS:
        raise ValueError(f"labels: expected noiseless or stochastic, got {labels!r}")
    learner = AdvantageLearnerSettings(**cell["learner"])
    mdp = build_mdp(domain, spec)
    rng = np.random.default_rng(dataset_seed(spec, size, labels, seed))
    t0 = time.perf_counter()
    dataset = make_synthetic_dataset(
        mdp,
        size,
        rng,
        label_model="regret",
        noise="stochastic" if labels == "stochastic" else "noiseless",
        exclude_absorbing=not bool(cell["include_absorbing"]),
        gamma=float(cell["gamma"]),
    )
    t1 = time.perf_counter()
    model = AdvantageLearner(
        mdp,
        seed=stable_seed("advantage-learner", dict(spec), size, labels, seed) % (2**31),
        n_steps=learner.n_steps,
        learning_rate=learner.learning_rate,
        optimizer=learner.optimizer,
        select_best=learner.select_best,
        device=str(cell.get("device", "auto")),
        init_std=learner.init_std,
    )
    model.learn(dataset)
    t2 = time.perf_counter()
    term = np.asarray(mdp.terminal_mask, dtype=bool)
    absorbing = dataset.first.has_absorbing(term) | dataset.second.has_absorbing(term)
    info: dict[str, Any] = {
        "dataset_seconds": t1 - t0,
        "train_seconds": t2 - t1,
        "fraction_pairs_with_absorbing": float(absorbing.mean()) if absorbing.size else 0.0,
        "final_loss": model.final_loss_,
        "best_loss": model.best_loss_,
        "n_steps_done": int(model.n_steps_done_),
    }
    return np.asarray(model.advantage_table, dtype=np.float64), info


def run_advantage_cell(cell: Mapping[str, Any], domain: ExperimentDomain) -> dict[str, Any]:
    """Learn Â* for one (MDP, size, labels, with/without absorbing) cell and score its three uses.

    Result keys: the scaled return of each use in :data:`~rlhf.experiments.advantage.ADVANTAGE_USES`,
    ``max_advantage`` (the list of ``max_a Â*(s, a)`` over the start states, Figs. 8–9), its mean /
    mean |·| / median, and the fit facts of :func:`learn_advantage_table`.
    """
    spec = cell["mdp"]
    table, info = learn_advantage_table(cell, domain)
    mdp = build_mdp(domain, spec)
    evaluator = evaluator_for(domain, spec, float(cell["gamma"]))
    t0 = time.perf_counter()
    scores = score_advantage(evaluator, table)
    maxes = max_advantage(table, np.asarray(mdp.initial_state_dist) > 0)
    result: dict[str, Any] = {k: scores[k] for k in ADVANTAGE_USES}
    result.update(
        {
            "max_advantage": np.round(maxes, 6).tolist(),
            "max_advantage_mean": float(maxes.mean()),
            "max_advantage_mean_abs": float(np.abs(maxes).mean()),
            "max_advantage_median": float(np.median(maxes)),
            "n_states": int(table.shape[0]),
            "eval_seconds": time.perf_counter() - t0,
        }
    )
    result.update(info)
    return result


def advantage_compute_seconds(results: Sequence[Mapping[str, Any]]) -> float:
    """Summed compute time of advantage cells (dataset draw + training + evaluation)."""
    return float(sum(r["dataset_seconds"] + r["train_seconds"] + r["eval_seconds"] for r in results))
