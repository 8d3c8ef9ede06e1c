"""Aggregation over seeds: a mean with a 95 % Student-t confidence band, for numbers and for curves.

For ``n`` values ``x_1 … x_n`` (one per seed) the band is the two-sided confidence interval of the
mean under a normal model,

    ``mean ± t_{(1 + c)/2, n − 1} · s / √n``,   ``s`` = the sample standard deviation (``ddof = 1``),

with confidence ``c = 0.95`` by default (``t_{0.975, 1} = 12.706``, ``t_{0.975, 2} = 4.303``, …). One
value gives a zero-width band (no spread can be estimated); ``n`` equal values give that value
exactly, with a zero-width band.

* :func:`seed_band` — that band for one quantity;
* :func:`curve_band` — the band point by point for learning curves evaluated at the same steps,
  after clipping each curve (default to ``[−1, 1]``, as :func:`rlhf.callbacks.area_above_curve` and
  the plots do: scaled returns are unbounded below, and one seed looping at −30 would otherwise set
  the mean of the others);
* :func:`aggregate_methods` — a main-job ``results.json`` ``"methods"`` table over seeds.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import stats

__all__ = ["BAND_DESCRIPTION", "SeedBand", "aggregate_methods", "curve_band", "seed_band"]

CONFIDENCE = 0.95

BAND_DESCRIPTION = (
    "95% Student-t confidence interval of the mean over seeds: mean ± t(0.975, n−1)·s/√n "
    "(s: sample standard deviation); learning curves are clipped to [−1, 1] before averaging"
)
"""What ``low``/``high`` mean, written into a multi-seed ``results.json``."""


@dataclass(frozen=True)
class SeedBand:
    """Mean of ``n`` per-seed values and its confidence band ``[low, high]``."""

    mean: float
    low: float
    high: float
    n: int


def _t_half_width(std: NDArray[np.float64], n: int, confidence: float) -> NDArray[np.float64]:
    if n < 2:
        return np.zeros_like(std)
    t = float(stats.t.ppf(0.5 + confidence / 2.0, df=n - 1))
    return np.asarray(t * std / math.sqrt(n), dtype=np.float64)


def _check_confidence(confidence: float) -> None:
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence: expected a level in (0, 1), got {confidence}")


def seed_band(values: ArrayLike, confidence: float = CONFIDENCE) -> SeedBand:
    """Mean and Student-t confidence band of per-seed ``values`` (see the module docstring).

    Raises:
        ValueError: on an empty, non-1-D or non-finite input, or ``confidence`` outside ``(0, 1)``.
    """
    _check_confidence(confidence)
    x = np.asarray(values, dtype=np.float64)
    if x.ndim != 1 or x.size == 0:
        raise ValueError(f"values: expected a non-empty (n,) sequence, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("values: expected finite numbers, got NaN or infinity")
    if np.all(x == x[0]):  # exactly: no rounding noise in the mean, a zero-width band
        return SeedBand(float(x[0]), float(x[0]), float(x[0]), int(x.size))
    mean = float(x.mean())
    std = np.asarray(x.std(ddof=1), dtype=np.float64)
    half = float(_t_half_width(std, x.size, confidence))
    return SeedBand(mean, mean - half, mean + half, int(x.size))


def curve_band(
    steps: Sequence[ArrayLike],
    values: Sequence[ArrayLike],
    clip: tuple[float, float] | None = (-1.0, 1.0),
    confidence: float = CONFIDENCE,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Point-by-point mean and band of per-seed curves evaluated at the same steps.

    Args:
        steps: one ``(m,)`` array of x positions per seed; all must be equal.
        values: one ``(m,)`` curve per seed.
        clip: ``(low, high)`` applied to every curve before averaging, or None.
        confidence: level of the band.

    Returns:
        ``(steps (m,), mean (m,), low (m,), high (m,))``.

    Raises:
        ValueError: no curves, a shape mismatch, different steps across seeds, or non-finite values.
    """
    _check_confidence(confidence)
    if len(steps) == 0 or len(steps) != len(values):
        raise ValueError(
            f"curve_band: expected one steps array per curve, got {len(steps)} and {len(values)}"
        )
    x = np.asarray(steps[0], dtype=np.float64)
    ys = []
    for i, (s, v) in enumerate(zip(steps, values)):
        xi, yi = np.asarray(s, dtype=np.float64), np.asarray(v, dtype=np.float64)
        if xi.shape != x.shape or not np.array_equal(xi, x):
            raise ValueError(f"curve {i}: evaluated at other steps than curve 0; the band needs equal steps")
        if yi.shape != x.shape:
            raise ValueError(f"curve {i}: values of shape {yi.shape} for steps of shape {x.shape}")
        if not np.all(np.isfinite(yi)):
            raise ValueError(f"curve {i}: contains NaN or infinite values")
        ys.append(yi if clip is None else np.clip(yi, *clip))
    y = np.stack(ys)
    equal = np.all(y == y[0], axis=0)  # exactly: no rounding noise where every seed agrees
    mean = np.where(equal, y[0], y.mean(axis=0))
    std = np.where(equal, 0.0, y.std(axis=0, ddof=1) if y.shape[0] > 1 else 0.0)
    half = _t_half_width(std, y.shape[0], confidence)
    return x, mean, mean - half, mean + half


def aggregate_methods(per_seed: Sequence[Mapping[str, Mapping[str, Any]]]) -> dict[str, dict[str, Any]]:
    """Combine the ``"methods"`` tables of single-seed main-job runs (same flags, different seeds).

    Each method keeps the single-seed keys with the mean over seeds as value (``scaled_return``,
    ``average_return``, ``aac`` — ``None`` stays ``None`` —, ``best_scaled_return``, ``env_steps``,
    ``curve``), and adds ``scaled_return_band`` / ``aac_band`` (``[low, high]``), ``curve.low`` /
    ``curve.high`` and ``per_seed`` (the per-seed ``scaled_return`` and ``aac`` lists, in input order).

    Raises:
        ValueError: the tables name different methods, or a method's curves or step counts differ.
    """
    if not per_seed:
        raise ValueError("aggregate_methods: expected at least one run")
    keys = list(per_seed[0])
    for i, methods in enumerate(per_seed):
        if list(methods) != keys:
            raise ValueError(f"run {i}: methods {sorted(methods)} differ from run 0's {sorted(keys)}")
    out: dict[str, dict[str, Any]] = {}
    for key in keys:
        runs = [m[key] for m in per_seed]
        steps = {int(r["env_steps"]) for r in runs}
        if len(steps) != 1:
            raise ValueError(f"{key}: env_steps differ across runs ({sorted(steps)})")
        scaled = seed_band([r["scaled_return"] for r in runs])
        entry: dict[str, Any] = {
            "scaled_return": scaled.mean,
            "scaled_return_band": [scaled.low, scaled.high],
            "average_return": seed_band([r["average_return"] for r in runs]).mean,
            "env_steps": steps.pop(),
        }
        aacs = [r["aac"] for r in runs]
        if any(a is None for a in aacs):
            entry["aac"], entry["aac_band"] = None, None
        else:
            aac = seed_band(aacs)
            entry["aac"], entry["aac_band"] = aac.mean, [aac.low, aac.high]
        if all("curve" in r for r in runs):
            entry["best_scaled_return"] = seed_band([r["best_scaled_return"] for r in runs]).mean
            try:
                x, mean, low, high = curve_band(
                    [r["curve"]["steps"] for r in runs], [r["curve"]["scaled_return"] for r in runs]
                )
            except ValueError as e:
                raise ValueError(f"{key}: {e}") from None
            entry["curve"] = {
                "steps": [int(s) for s in x],
                "scaled_return": mean.tolist(),
                "low": low.tolist(),
                "high": high.tolist(),
            }
        entry["per_seed"] = {"scaled_return": [r["scaled_return"] for r in runs], "aac": aacs}
        out[key] = entry
    return out
