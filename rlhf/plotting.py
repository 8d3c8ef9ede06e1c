"""Figures from arrays: learning curves, legends that hide no data, atomic saves (matplotlib, ``Agg``).

Nothing here knows about a particular environment: curves are ``(steps, scaled_returns)`` arrays.
Board heatmaps are the domain's (``delivery_env.heatmaps``).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rlhf.io import atomic_open

__all__ = ["legend_outside", "plot_learning_curves", "pyplot", "save_figure"]


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the non-interactive Agg backend (imported on first use)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def legend_outside(ax: Any, *, fontsize: float = 7) -> Any:
    """A legend of ``ax``'s labelled artists to the right of the axes, where it can hide no data point
    (scaled-return curves crowd the top and bottom of the axes, where an inside legend sits). Give it
    the rightmost axes of a row of panels."""
    return ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=fontsize, borderaxespad=0.0)


def save_figure(fig: Any, path: str | os.PathLike[str], *, dpi: int = 120, close: bool = True) -> Path:
    """Lay out ``fig`` and write it atomically (format from the suffix); close it unless ``close=False``."""
    path = Path(path)
    try:
        fig.tight_layout()
        with atomic_open(path, "wb") as f:
            fig.savefig(f, format=path.suffix.lstrip(".") or "png", dpi=dpi)
    finally:
        if close:
            pyplot().close(fig)
    return path


_MARKERS = ("o", "s", "^", "v", "D", "P", "X", "*", "<", ">")
_LEVEL_STYLES: tuple[Any, ...] = ("--", ":", "-.", (0, (5, 1, 1, 1)))
_LEVEL_COLORS = ("black", "dimgray", "tab:brown", "tab:olive")
_LEVEL_MARKERS = ("*", "x", "+", "1")


def plot_learning_curves(
    curves: dict[str, tuple[NDArray[Any], NDArray[Any]]],
    path: str | os.PathLike[str],
    *,
    levels: dict[str, float] | None = None,
    bands: dict[str, tuple[NDArray[Any], NDArray[Any]]] | None = None,
    level_bands: dict[str, tuple[float, float]] | None = None,
    band_label: str = "band",
    finals: dict[str, tuple[float, tuple[float, float] | None]] | None = None,
    title: str = "Scaled return under the true reward",
    clip: tuple[float, float] = (-1.0, 1.0),
    xlabel: str = "environment steps",
) -> Path:
    """Scaled return vs environment steps, one line per method, zero-sample methods as level lines;
    a side panel gives every method's final value on its own row.

    Curves that coincide (several methods converged to 1, or clipped at the bottom) stay apart: each
    has its own colour and marker shape, and the markers are staggered (of ``n`` lines, curves then
    level lines, line ``i`` marks evaluations ``i, i + n, i + 2n, …``), so a shared stretch of line
    shows each method's marker in turn; level lines have their own dash style too. The right panel ("final value")
    puts each method on a separate row, so equal values read as equal, not as one line.

    Args:
        curves: ``label -> (steps (n,), scaled_returns (n,))``.
        path: output image (``.png``), written atomically.
        levels: ``label -> scaled return`` of methods that use no env samples (horizontal lines).
        bands: ``label -> (low (n,), high (n,))``: a shaded band around that curve (e.g. a confidence
            interval over seeds, :func:`rlhf.aggregate.curve_band`).
        level_bands: ``label -> (low, high)``: a shaded band around that level line.
        band_label: what the shading is, for the legend (e.g. ``"95% t-interval over 3 seeds"``).
        finals: ``label -> (value, (low, high) or None)`` for the final-value panel, where it should
            not be the curve's last point (e.g. the mean of unclipped per-seed values) or the level.
        title: figure title.
        clip: y values are clipped to this range for display (scaled returns are unbounded below);
            the axis label says so, and the side panel prints the unclipped final values.
        xlabel: x-axis label.

    Returns:
        The path written.

    Raises:
        ValueError: a curve's steps and values (or band) differ in shape, or a band names no curve.
    """
    levels = dict(levels or {})
    data = _curve_data(curves, dict(bands or {}), clip)
    level_bands = dict(level_bands or {})
    unknown = sorted(set(level_bands) - set(levels))
    if unknown:
        raise ValueError(f"level_bands: {unknown} name no level")
    low, high = clip
    plt = pyplot()
    fig, (ax, side) = plt.subplots(1, 2, figsize=(15, 6.5), gridspec_kw={"width_ratios": [2.6, 1.0]})
    n_lines = len(data) + len(levels)
    rows = _draw_curves(ax, data, clip, n_lines)
    grid = np.unique(np.concatenate([x for _, x, _, _ in data])) if data else np.array([])
    rows[:0] = _draw_levels(ax, levels, level_bands, grid, (len(data), n_lines), clip)
    if any(band is not None for *_, band in data) or level_bands:
        ax.fill_between([], [], [], color="gray", alpha=0.25, label=f"shaded: {band_label}")
    ax.axhline(1.0, color="lightgray", linewidth=0.8, zorder=0)
    ax.axhline(0.0, color="lightgray", linewidth=0.8, zorder=0)
    ax.set_ylim(low - 0.05 * (high - low), high + 0.05 * (high - low))
    ax.set_xlabel(xlabel)
    ax.set_ylabel(f"scaled return (1 optimal, 0 uniform random; clipped to [{low:g}, {high:g}])")
    ax.set_title(title, fontsize=10)
    ax.grid(True, alpha=0.3)
    # Below the axes: curves sit at the top (1) and the bottom (clipped at `low`), where an inside
    # legend would hide them.
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2, fontsize=8, frameon=False)
    finals = finals or {}
    rows = [(r[0], *finals[r[0]], r[3], r[4]) if r[0] in finals else r for r in rows]
    _draw_final_values(side, rows, clip)
    return save_figure(fig, path)


_Curve = tuple[
    str, NDArray[np.float64], NDArray[np.float64], "tuple[NDArray[np.float64], NDArray[np.float64]] | None"
]
_Row = tuple[str, float, "tuple[float, float] | None", str, str]
"""A row of the final-value panel: label, value, band, colour, marker."""


def _curve_data(
    curves: dict[str, tuple[NDArray[Any], NDArray[Any]]],
    bands: dict[str, tuple[NDArray[Any], NDArray[Any]]],
    clip: tuple[float, float],
) -> list[_Curve]:
    unknown = sorted(set(bands) - set(curves))
    if unknown:
        raise ValueError(f"bands: {unknown} name no curve")
    data: list[_Curve] = []
    for label, (steps, values) in curves.items():
        x = np.asarray(steps, dtype=np.float64)
        y = np.asarray(values, dtype=np.float64)
        if x.shape != y.shape:
            raise ValueError(f"curve {label!r}: steps {x.shape} and values {y.shape} differ in shape")
        band = None
        if label in bands:
            lo, hi = (np.clip(np.asarray(b, dtype=np.float64), *clip) for b in bands[label])
            if lo.shape != x.shape or hi.shape != x.shape:
                raise ValueError(f"bands[{label!r}]: expected two arrays of shape {x.shape}")
            band = (lo, hi)
        data.append((label, x, y, band))
    return data


def _draw_curves(ax: Any, data: list[_Curve], clip: tuple[float, float], n_lines: int) -> list[_Row]:
    """Each curve in its colour and marker; curve ``i`` of ``n_lines`` lines marks evaluations
    ``i, i + n_lines, …`` (no two lines mark the same evaluation); bands shaded."""
    k = max(n_lines, 1)
    rows: list[_Row] = []
    for i, (label, x, y, band) in enumerate(data):
        color, marker = f"C{i % 10}", _MARKERS[i % len(_MARKERS)]
        ax.plot(
            x,
            np.clip(y, *clip),
            color=color,
            marker=marker,
            markersize=6,
            markevery=(i % k, k),
            markerfacecolor="none" if i % 2 else color,
            linewidth=1.5,
            label=label,
            zorder=3,
        )
        if band is not None:
            ax.fill_between(x, band[0], band[1], color=color, alpha=0.15, linewidth=0, zorder=1)
        final_band = None if band is None else (float(band[0][-1]), float(band[1][-1]))
        rows.append((label, float(y[-1]), final_band, color, marker))
    return rows


def _draw_levels(
    ax: Any,
    levels: dict[str, float],
    level_bands: dict[str, tuple[float, float]],
    grid: NDArray[np.float64],
    lines: tuple[int, int],
    clip: tuple[float, float],
) -> list[_Row]:
    """Level lines in their own dash style; level ``j`` after ``n_curves`` curves (of ``n_lines`` lines)
    marks grid points ``n_curves + j, … + n_lines, …``, where no curve has a marker."""
    rows: list[_Row] = []
    n_curves, n_lines = lines
    for j, (label, value) in enumerate(levels.items()):
        style, color = _LEVEL_STYLES[j % len(_LEVEL_STYLES)], _LEVEL_COLORS[j % len(_LEVEL_COLORS)]
        marker = _LEVEL_MARKERS[j % len(_LEVEL_MARKERS)]
        y_level = float(np.clip(value, *clip))
        text = f"{label} = {value:.4f}"
        width = 2.0 if j == 0 else 1.3
        if grid.size:
            every = ((n_curves + j) % grid.size, n_lines)
            ax.plot(
                grid,
                np.full(grid.size, y_level),
                linestyle=style,
                color=color,
                marker=marker,
                markersize=9,
                markevery=every,
                linewidth=width,
                label=text,
                zorder=4,
            )
        else:
            ax.axhline(y_level, linestyle=style, color=color, linewidth=width, label=text)
        lb = level_bands.get(label)
        if lb is not None:
            ax.axhspan(*np.clip(lb, *clip), color=color, alpha=0.08, linewidth=0, zorder=0)
        rows.append(
            (label, float(value), None if lb is None else (float(lb[0]), float(lb[1])), color, marker)
        )
    return rows


def _draw_final_values(ax: Any, rows: list[_Row], clip: tuple[float, float]) -> None:
    """One row per method: its final scaled return (clipped dot, band as an error bar, exact value)."""
    low, high = clip
    for r, (_, value, band, color, marker) in enumerate(rows):
        y = len(rows) - 1 - r
        v = float(np.clip(value, low, high))
        if band is not None:
            b0, b1 = float(np.clip(band[0], low, high)), float(np.clip(band[1], low, high))
            ax.plot([b0, b1], [y, y], color=color, linewidth=4, alpha=0.35, solid_capstyle="butt")
        ax.plot([v], [y], marker=marker, color=color, markersize=8, linestyle="none")
        ax.annotate(f"{value:.4f}", (v, y), xytext=(6, 4), textcoords="offset points", fontsize=8)
    ax.set_yticks(range(len(rows)))
    ax.set_yticklabels([row[0] for row in reversed(rows)], fontsize=8)
    ax.set_xlim(low - 0.1 * (high - low), high + 0.25 * (high - low))
    ax.set_ylim(-0.7, len(rows) - 0.3)
    ax.axvline(1.0, color="lightgray", linewidth=0.8, zorder=0)
    ax.axvline(0.0, color="lightgray", linewidth=0.8, zorder=0)
    ax.set_xlabel(f"final scaled return (dot clipped to [{low:g}, {high:g}]; text: unclipped)", fontsize=8)
    ax.set_title("final value of each method", fontsize=10)
    ax.yaxis.tick_right()
    ax.grid(True, axis="x", alpha=0.3)
