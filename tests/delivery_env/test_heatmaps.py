"""Board heatmaps: files written atomically, bad shapes refused before drawing, legible numbers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from delivery_env import delivery_task
from delivery_env.heatmaps import BoardPanel, contrasting_text_color, plot_board_heatmaps, value_font_size
from rlhf.plotting import pyplot

PNG = b"\x89PNG\r\n\x1a\n"


def _no_open_figures() -> bool:
    return not pyplot().get_fignums()


def test_board_heatmaps_png(tmp_path: Path) -> None:
    policy = np.zeros((6, 4))
    policy[:, 3] = 1.0
    out = plot_board_heatmaps(
        [
            BoardPanel("values", np.arange(6.0), policy=policy),
            BoardPanel("table", np.arange(24.0).reshape(6, 4), cmap="RdBu", center=True),
        ],
        (2, 3),
        tmp_path / "h.png",
        cell_labels=["G.S", "~CH"],
        mask=np.array([0, 0, 0, 0, 0, 1], dtype=bool),
        no_arrows=np.array([1, 0, 0, 0, 0, 0], dtype=bool),
        title="t",
    )
    assert out.read_bytes()[:8] == PNG and _no_open_figures()
    assert [p.name for p in tmp_path.iterdir()] == ["h.png"]


def test_board_heatmaps_with_the_board_picture(tmp_path: Path) -> None:
    board = delivery_task()
    out = plot_board_heatmaps(
        [BoardPanel("index", np.arange(board.n_states, dtype=float))], None, tmp_path / "b.png", board=board
    )
    assert out.read_bytes()[:8] == PNG and _no_open_figures()
    with pytest.raises(ValueError, match=r"differs from the board's \(10, 10\)"):
        plot_board_heatmaps([], (2, 3), tmp_path / "c.png", board=board)


@pytest.mark.parametrize(
    "panels, kwargs, match",
    [
        ([BoardPanel("ok", np.zeros(6)), BoardPanel("short", np.zeros(5))], {}, "'short'"),
        ([BoardPanel("pi", np.zeros(6), policy=np.zeros((6, 3)))], {}, "policy shape"),
        ([BoardPanel("ok", np.zeros(6))], {"cell_labels": ["abc"]}, "cell_labels"),
    ],
)
def test_board_heatmaps_refuse_bad_shapes(tmp_path: Path, panels, kwargs, match) -> None:
    with pytest.raises(ValueError, match=match):
        plot_board_heatmaps(panels, (2, 3), tmp_path / "h.png", **kwargs)
    assert not list(tmp_path.iterdir()) and _no_open_figures()


def test_value_font_size_follows_the_cell_size() -> None:
    # five characters of about 0.6 em must fit in 90 % of the cell
    assert value_font_size(30.0) == pytest.approx(0.9 * 30.0 / 3.0)
    assert value_font_size(30.0) > value_font_size(20.0)
    assert value_font_size(1.0) == 4.0 and value_font_size(500.0) == 11.0


def test_text_contrasts_with_the_cell_colour() -> None:
    import matplotlib

    assert contrasting_text_color((1.0, 1.0, 1.0, 1.0)) == "black"
    assert contrasting_text_color((0.0, 0.0, 0.0, 1.0)) == "white"
    viridis = matplotlib.colormaps["viridis"]
    assert contrasting_text_color(viridis(0.0)) == "white"  # dark purple
    assert contrasting_text_color(viridis(1.0)) == "black"  # light yellow
