"""Heatmaps of per-cell quantities on a delivery board (matplotlib), with policy arrows and tiles.

Each :class:`BoardPanel` is an ``(S,)`` array (or ``(S, A)``, reduced by ``max`` over actions) shown on
the ``(height, width)`` grid (``state = row * width + col``), optionally with a policy drawn as arrows
along :data:`delivery_env.mdp.ACTION_DELTAS` (the one move table) and the board's tile characters in
the corner of each cell. With ``board=`` the board's picture (:func:`delivery_env.rendering.render_board`,
the same renderer as the env's ``rgb_array`` and the web app) is the first panel, and the shape and
tile characters are taken from it.

Readability: the value printed in a cell is sized from the cell's size on the page and drawn in black
or white, whichever contrasts with the cell's colour; rows and columns are numbered and labelled.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from delivery_env.board import Board
from delivery_env.mdp import ACTION_DELTAS
from delivery_env.rendering import render_board
from rlhf.plotting import pyplot, save_figure

__all__ = ["BoardPanel", "contrasting_text_color", "plot_board_heatmaps", "value_font_size"]

PANEL_INCHES = (5.4, 5.0)
"""Width and height of one panel (inches)."""
VALUE_OFFSET = 0.3
"""A cell's value is printed this far (in cells) below its centre, under the arrows."""
ARROW_OFFSET, ARROW_LENGTH = -0.1, 0.3
"""Policy arrows start this far below the centre (above it when negative) and are this long at p = 1."""
MAX_ANNOTATED_CELLS = 400
"""Boards with more cells get no per-cell numbers (they would not be legible)."""


@dataclass(frozen=True)
class BoardPanel:
    """One heatmap on the board.

    Attributes:
        title: panel title.
        values: ``(S,)`` one value per cell (NaN cells are blank), or ``(S, A)`` reduced by ``max``
            over actions.
        policy: optional ``(S, A)`` action probabilities drawn as arrows (length ∝ probability).
        cmap: matplotlib colormap name.
        center: if True, a diverging colour scale centred at 0.
    """

    title: str
    values: NDArray[np.float64]
    policy: NDArray[np.float64] | None = None
    cmap: str = "viridis"
    center: bool = False


def value_font_size(cell_points: float, n_chars: int = 5) -> float:
    """A font size (points) at which ``n_chars`` characters fit in a cell ``cell_points`` wide.

    A digit is about 0.6 em wide; the size is kept between 4 and 11 points.
    """
    return float(np.clip(0.9 * cell_points / (0.6 * max(n_chars, 1)), 4.0, 11.0))


def contrasting_text_color(rgba: Sequence[float]) -> str:
    """``"black"`` on a light colour, ``"white"`` on a dark one (relative luminance, sRGB weights)."""
    r, g, b = (float(x) for x in rgba[:3])
    return "black" if 0.2126 * r + 0.7152 * g + 0.0722 * b > 0.45 else "white"


def plot_board_heatmaps(
    panels: Sequence[BoardPanel],
    shape: tuple[int, int] | None,
    path: str | os.PathLike[str],
    *,
    cell_labels: Sequence[str] | NDArray[Any] | None = None,
    mask: NDArray[np.bool_] | None = None,
    no_arrows: NDArray[np.bool_] | None = None,
    annotate: bool = True,
    ncols: int = 3,
    title: str | None = None,
    board: Board | None = None,
) -> Path:
    """Heatmaps of per-cell quantities on the grid, with optional policy arrows and cell labels.

    Args:
        panels: the panels (see :class:`BoardPanel`).
        shape: grid ``(height, width)``; ``S = height · width`` (None: the ``board``'s).
        path: output image, written atomically.
        cell_labels: ``(H,)`` strings of ``W`` characters (e.g. a board's tile characters) or an
            ``(H, W)`` array of strings, printed in the corner of each cell (default: the ``board``'s).
        mask: ``(S,)`` cells shown blank in every panel (e.g. houses).
        no_arrows: ``(S,)`` cells where policies are not drawn (e.g. terminal states).
        annotate: print each cell's value (boards of at most :data:`MAX_ANNOTATED_CELLS` cells).
        ncols: panels per row.
        title: figure title.
        board: if given, its picture is drawn as the first panel.

    Returns:
        The path written.

    Raises:
        ValueError: if a panel's array does not have ``S`` rows, or ``shape`` and ``board`` disagree.
    """
    h, w = _shape(shape, board)
    if cell_labels is None and board is not None:
        cell_labels = board.to_strings()
    labels = _cell_label_grid(cell_labels, h, w)
    values = [_panel_values(panel, h * w, mask) for panel in panels]  # refuse bad shapes before drawing
    n = len(panels) + (board is not None)
    ncols = max(1, min(ncols, n))
    nrows = int(np.ceil(n / ncols))
    plt = pyplot()
    fig, axes = plt.subplots(
        nrows, ncols, figsize=(PANEL_INCHES[0] * ncols, PANEL_INCHES[1] * nrows), squeeze=False
    )
    try:
        flat = list(axes.ravel())
        if board is not None:
            _draw_board_picture(flat.pop(0), board)
        for ax, panel, vals in zip(flat, panels, values):
            _draw_panel(fig, ax, panel, vals, (h, w), labels, no_arrows, annotate)
        for ax in flat[len(panels) :]:
            ax.axis("off")
        if title:
            fig.suptitle(title)
        out = save_figure(fig, path, close=False)
    finally:
        plt.close(fig)
    return out


def _shape(shape: tuple[int, int] | None, board: Board | None) -> tuple[int, int]:
    if board is not None:
        if shape is not None and tuple(shape) != board.shape:
            raise ValueError(f"shape {tuple(shape)} differs from the board's {board.shape}")
        return board.shape
    if shape is None:
        raise ValueError("plot_board_heatmaps: give the grid shape or the board")
    h, w = (int(x) for x in shape)
    return h, w


def _draw_panel(
    fig: Any,
    ax: Any,
    panel: BoardPanel,
    vals: NDArray[np.float64],
    shape: tuple[int, int],
    labels: NDArray[Any] | None,
    no_arrows: NDArray[np.bool_] | None,
    annotate: bool,
) -> None:
    h, w = shape
    grid = vals.reshape(h, w)
    finite = grid[np.isfinite(grid)]
    vmin, vmax = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    if panel.center:
        bound = max(abs(vmin), abs(vmax), 1e-12)
        vmin, vmax = -bound, bound
    image = ax.imshow(grid, cmap=panel.cmap, vmin=vmin, vmax=vmax, origin="upper")
    fig.colorbar(image, ax=ax, fraction=0.046, pad=0.03)
    cell_points = _cell_points(fig, ax, w)
    if annotate and h * w <= MAX_ANNOTATED_CELLS:
        _draw_values(ax, grid, image, value_font_size(cell_points))
    if labels is not None:
        _draw_labels(ax, labels, grid, image, value_font_size(cell_points, n_chars=4))
    if panel.policy is not None:
        keep = np.isfinite(vals)
        if no_arrows is not None:
            keep &= ~np.asarray(no_arrows, dtype=bool)
        _draw_policy(ax, panel, keep, w)
    ax.set_title(panel.title, fontsize=9)
    _label_axes(ax, h, w)


def _label_axes(ax: Any, h: int, w: int) -> None:
    step = max(1, int(np.ceil(max(h, w) / 20)))
    ax.set_xticks(range(0, w, step))
    ax.set_yticks(range(0, h, step))
    ax.tick_params(labelsize=7)
    ax.set_xlabel("column", fontsize=8)
    ax.set_ylabel("row", fontsize=8)


def _draw_board_picture(ax: Any, board: Board) -> None:
    h, w = board.shape
    ax.imshow(render_board(board, cell_size=32), extent=(-0.5, w - 0.5, h - 0.5, -0.5))
    ax.set_title("the board", fontsize=9)
    _label_axes(ax, h, w)


def _cell_points(fig: Any, ax: Any, w: int) -> float:
    """The width of one cell on the page, in points (after the colorbar took its share)."""
    fig_width_points = fig.get_figwidth() * 72.0
    return float(ax.get_position().width * fig_width_points / max(w, 1))


def _cell_label_grid(cell_labels: Sequence[str] | NDArray[Any] | None, h: int, w: int) -> NDArray[Any] | None:
    if cell_labels is None:
        return None
    labels = (
        np.array([list(row) for row in cell_labels])
        if not isinstance(cell_labels, np.ndarray)
        else cell_labels
    )
    if labels.shape != (h, w):
        raise ValueError(f"cell_labels: expected {h} rows of {w} characters, got shape {labels.shape}")
    return labels


def _panel_values(panel: BoardPanel, s_count: int, mask: NDArray[np.bool_] | None) -> NDArray[np.float64]:
    """``(S,)`` the panel's values (max over actions for an ``(S, A)`` array), NaN on ``mask``."""
    vals = np.asarray(panel.values, dtype=np.float64)
    if vals.ndim == 2:
        vals = vals.max(axis=1)
    if vals.shape != (s_count,):
        raise ValueError(f"panel {panel.title!r}: expected {s_count} cells, got shape {vals.shape}")
    vals = vals.copy()
    if mask is not None:
        vals[np.asarray(mask, dtype=bool)] = np.nan
    if panel.policy is not None:
        pi = np.asarray(panel.policy)
        if pi.shape != (s_count, ACTION_DELTAS.shape[0]):
            raise ValueError(
                f"panel {panel.title!r}: policy shape {pi.shape}, expected ({s_count}, {ACTION_DELTAS.shape[0]})"
            )
    return vals


def _text_color(image: Any, value: float) -> str:
    if not np.isfinite(value):
        return "black"
    return contrasting_text_color(image.cmap(image.norm(value)))


def _draw_values(ax: Any, grid: NDArray[np.float64], image: Any, fontsize: float) -> None:
    h, w = grid.shape
    for r in range(h):
        for c in range(w):
            v = grid[r, c]
            if np.isfinite(v):
                ax.text(
                    c,
                    r + VALUE_OFFSET,
                    f"{v:.3g}",
                    ha="center",
                    va="center",
                    fontsize=fontsize,
                    color=_text_color(image, v),
                )


def _draw_labels(
    ax: Any, labels: NDArray[Any], grid: NDArray[np.float64], image: Any, fontsize: float
) -> None:
    h, w = labels.shape
    for r in range(h):
        for c in range(w):
            if labels[r, c].strip() not in ("", "."):
                ax.text(
                    c - 0.42,
                    r - 0.28,
                    labels[r, c],
                    ha="left",
                    va="center",
                    fontsize=fontsize,
                    fontweight="bold",
                    color=_text_color(image, grid[r, c]),
                )


def _draw_policy(ax: Any, panel: BoardPanel, keep: NDArray[np.bool_], w: int) -> None:
    """Arrows of length ∝ probability for the panel's policy on the ``keep`` cells."""
    assert panel.policy is not None
    s_count = keep.shape[0]
    pi = np.asarray(panel.policy, dtype=np.float64)
    ys, xs = np.divmod(np.arange(s_count), w)
    for a, (dr, dc) in enumerate(ACTION_DELTAS):
        p = pi[:, a] * keep
        sel = p > 0
        ax.quiver(
            xs[sel],
            ys[sel] + ARROW_OFFSET,
            dc * p[sel] * ARROW_LENGTH,
            dr * p[sel] * ARROW_LENGTH,
            angles="xy",
            scale_units="xy",
            scale=1,
            color="white",
            width=0.006,
            edgecolor="black",
            linewidth=0.3,
        )
