"""Figures from arrays: files written atomically, bad shapes refused before drawing, no leaked figures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rlhf.plotting import legend_outside, plot_learning_curves, pyplot

PNG = b"\x89PNG\r\n\x1a\n"


def _no_open_figures() -> bool:
    return not pyplot().get_fignums()


def test_learning_curves_png(tmp_path: Path) -> None:
    out = plot_learning_curves(
        {"a": (np.arange(5) * 100, np.linspace(-3, 1, 5)), "b": ([0, 400], [0.0, 1.0])},
        tmp_path / "c.png",
        levels={"greedy": 0.99, "other": -7.0},
    )
    assert out == tmp_path / "c.png" and out.read_bytes()[:8] == PNG
    assert [p.name for p in tmp_path.iterdir()] == ["c.png"]  # no temporary file left
    assert _no_open_figures()


def test_learning_curves_refuse_mismatched_shapes(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="'a'"):
        plot_learning_curves({"a": (np.arange(3), np.zeros(4))}, tmp_path / "c.png")
    assert not list(tmp_path.iterdir()) and _no_open_figures()


def test_legend_outside_hides_no_data_point() -> None:
    """Lines that crowd the top and bottom of the axes (as scaled returns do): the legend lies wholly
    outside every axes of a two-column figure, so it can cover no data point."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.4), squeeze=False)
    try:
        x = np.geomspace(300, 30000, 5)
        for ax in axes[0]:
            for k, y in enumerate((np.ones(5), np.linspace(-1, 1, 5), -np.ones(5), np.zeros(5))):
                ax.plot(x, y, marker="o", label=f"a fairly long label for curve number {k}")
            ax.set_xscale("log")
        legend = legend_outside(axes[0][-1])
        fig.tight_layout()
        fig.canvas.draw()
        box = legend.get_window_extent()
        for ax in axes.ravel():
            assert not box.overlaps(ax.get_window_extent()), "the legend overlaps an axes"
        assert box.x0 >= axes[0][-1].get_window_extent().x1
        assert box.x1 <= fig.bbox.x1 + 1.0  # and it is inside the figure (tight_layout made room)
    finally:
        plt.close(fig)
