"""Checks for loading a saved neural learner (:meth:`rlhf.learners.neural.NeuralLearner.load`): its
``state_dict``, training record and random generator, each refused with one line naming the file."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

__all__ = ["load_checked_state", "restore_generator", "training_record"]

_INTEGERS = ("num_timesteps", "epochs_done_", "best_epoch_")


def load_checked_state(model: nn.Module, state: Mapping[str, torch.Tensor], file: Path) -> None:
    """``model.load_state_dict(state)`` after checking names, shapes, dtypes and finiteness.

    Raises:
        ValueError: a name missing or unexpected, another shape or dtype, NaN or infinity.
    """
    current = model.state_dict()
    if set(state) != set(current):
        extra, missing = sorted(set(state) - set(current)), sorted(set(current) - set(state))
        raise ValueError(
            f"{file}: the state_dict does not fit the saved settings "
            f"(unexpected {extra[:3]}, missing {missing[:3]})"
        )
    for name, value in state.items():
        if value.shape != current[name].shape or value.dtype != current[name].dtype:
            raise ValueError(
                f"{file}: {name} is {value.dtype} {tuple(value.shape)}, expected "
                f"{current[name].dtype} {tuple(current[name].shape)}"
            )
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise ValueError(f"{file}: {name} holds non-finite numbers")
    model.load_state_dict(state)


def training_record(state: Mapping[str, Any], numbers: Sequence[str], where: str) -> dict[str, Any]:
    """The learner attributes of a saved ``state`` object: ``numbers`` (≥ 0; the counters as ints),
    ``best_val_loss_`` (a number or null) and ``history_`` (a list of objects of numbers; null is NaN).

    Raises:
        ValueError: a value of another type, or a negative number.
    """
    values = {name: state.get(name) for name in numbers}
    bad = [k for k, v in values.items() if not isinstance(v, int | float) or isinstance(v, bool) or v < 0]
    best, history = state.get("best_val_loss_"), state.get("history_")
    if bad or not (best is None or (isinstance(best, int | float) and not isinstance(best, bool))):
        raise ValueError(f"{where}: state.{(bad or ['best_val_loss_'])[0]}: expected a number >= 0")
    if not isinstance(history, list) or not all(
        isinstance(h, dict) and all(v is None or isinstance(v, int | float) for v in h.values())
        for h in history
    ):
        raise ValueError(f"{where}: state.history_: expected a list of objects of numbers")
    out: dict[str, Any] = {k: int(v) if k in _INTEGERS else float(v) for k, v in values.items()}  # type: ignore[arg-type]
    out["best_val_loss_"] = None if best is None else float(best)
    out["history_"] = [{k: math.nan if v is None else float(v) for k, v in h.items()} for h in history]
    return out


def restore_generator(generator: torch.Generator, generator_state: NDArray[Any], where: str) -> None:
    """``generator.set_state`` from a saved ``uint8`` array.

    Raises:
        ValueError: an array that is not a 1-D ``uint8`` torch generator state.
    """
    if generator_state.dtype != np.uint8 or generator_state.ndim != 1:
        raise ValueError(f"{where}: generator_state: expected a 1-D uint8 array, got {generator_state.dtype}")
    try:
        generator.set_state(torch.from_numpy(generator_state.copy()))
    except RuntimeError as e:
        raise ValueError(f"{where}: generator_state: not a torch generator state ({e})") from None
