"""Learning-curve figure: coinciding curves and level lines stay distinguishable; bands are drawn."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

import rlhf.plotting as plotting
from rlhf.plotting import plot_learning_curves


@pytest.fixture
def figure(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """The figure plot_learning_curves builds (kept open), instead of only its PNG."""
    kept: list[Any] = []
    real = plotting.save_figure

    def keep(fig: Any, path: Any, **kwargs: Any) -> Path:
        kept.append(fig)
        return real(fig, path, close=False)

    monkeypatch.setattr(plotting, "save_figure", keep)
    yield kept
    for fig in kept:
        plotting.pyplot().close(fig)


def test_converged_curves_and_levels_at_one_are_told_apart(figure: list[Any], tmp_path: Path) -> None:
    steps = np.arange(0, 21) * 1000
    top = np.minimum(1.0, steps / 5000)
    curves = {f"method {i}": (steps, top) for i in range(4)}  # four curves converged to exactly 1
    out = plot_learning_curves(
        curves, tmp_path / "c.png", levels={"greedy": 1.0, "value iteration": 1.0}, title="t"
    )
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    main, side = figure[0].axes
    lines = {line.get_label(): line for line in main.get_lines() if not line.get_label().startswith("_")}
    assert set(lines) == {*curves, "greedy = 1.0000", "value iteration = 1.0000"}
    # Each line has its own (colour, marker, dash) and its markers sit at other evaluations.
    looks = {(str(line.get_color()), line.get_marker(), str(line.get_linestyle())) for line in lines.values()}
    assert len(looks) == len(lines)
    marked = [frozenset(np.asarray(line.get_xdata())[_marked(line)]) for line in lines.values()]
    assert all(a.isdisjoint(b) for i, a in enumerate(marked) for b in marked[i + 1 :]), marked
    # The legend names every line; the side panel gives every method its own row.
    assert {t.get_text() for t in main.get_legend().get_texts()} == set(lines)
    rows = [t.get_text() for t in side.get_yticklabels()]
    assert sorted(rows) == sorted([*curves, "greedy", "value iteration"])
    assert len({tuple(np.round(p, 6)) for p in _side_points(side)}) == len(rows)


def _marked(line: Any) -> np.ndarray:
    start, step = line.get_markevery()
    return np.arange(start, len(line.get_xdata()), step)


def _side_points(ax: Any) -> list[tuple[float, float]]:
    return [
        (float(line.get_xdata()[0]), float(line.get_ydata()[0]))
        for line in ax.get_lines()
        if line.get_linestyle() == "None"
    ]


def test_bands_are_shaded_and_checked(figure: list[Any], tmp_path: Path) -> None:
    steps = np.array([0, 10, 20])
    plot_learning_curves(
        {"a": (steps, np.array([0.0, 0.5, 1.0]))},
        tmp_path / "c.png",
        levels={"greedy": 0.9},
        bands={"a": (np.array([0.0, 0.2, 0.9]), np.array([0.0, 0.8, 1.0]))},
        level_bands={"greedy": (0.8, 1.0)},
        band_label="95% t-interval over 3 seeds",
        finals={"a": (-7.25, (-9.0, -5.5))},
    )
    main, side = figure[0].axes
    # The final-value panel prints the given (unclipped) value, not the curve's last point.
    assert {t.get_text() for t in side.texts} == {"0.9000", "-7.2500"}
    assert "shaded: 95% t-interval over 3 seeds" in {t.get_text() for t in main.get_legend().get_texts()}
    assert len(main.collections) >= 2  # the curve's band and the legend's swatch
    with pytest.raises(ValueError, match="bands"):
        plot_learning_curves({"a": (steps, steps)}, tmp_path / "d.png", bands={"b": (steps, steps)})
    with pytest.raises(ValueError, match=r"bands\['a'\]"):
        plot_learning_curves({"a": (steps, steps)}, tmp_path / "d.png", bands={"a": (steps[:2], steps[:2])})
    with pytest.raises(ValueError, match="level_bands"):
        plot_learning_curves({"a": (steps, steps)}, tmp_path / "d.png", level_bands={"x": (0.0, 1.0)})
    assert not (tmp_path / "d.png").exists()
