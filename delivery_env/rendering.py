"""Pictures of delivery boards: text (``"ansi"``) and numpy-drawn RGB images (``"rgb_array"``).

Only numpy (and the standard library's ``zlib`` for :func:`write_png`) is needed: no pygame, no PIL.

* :func:`render_text` — the board's text format (one character a cell) with the agent marked ``A``;
* :func:`render_board` — an ``(H·c, W·c, 3)`` ``uint8`` picture, ``c = cell_size`` pixels a cell:
  every tile kind has its own icon (flag = goal, house, sheep, coin, striped road block) drawn on a
  light road surface, or on a brown surface for the mud versions; thin grid lines; the agent as a blue
  disc with a white rim; optionally a path (a sequence of cells) drawn as a line through cell centres;
* :func:`write_png` — save such a picture as a PNG file (atomically).

The web app and the docs reuse :func:`render_board`.
"""

from __future__ import annotations

import itertools
import os
import struct
import zlib
from collections.abc import Sequence
from functools import lru_cache
from pathlib import Path
from typing import Union

import numpy as np
from numpy.typing import NDArray

from delivery_env._io import write_atomic
from delivery_env.board import Board, Tile

CellLike = Union[int, np.integer, tuple[int, int], Sequence[int]]
"""A cell given as a state index ``row * W + col`` or as ``(row, col)``."""

DEFAULT_CELL_SIZE = 48
_SUPERSAMPLE = 4

# Colours (RGB).
ROAD = (236, 233, 222)
MUD = (146, 100, 58)
GRID = (70, 70, 70)
FLAG = (214, 40, 40)
POLE = (50, 50, 50)
HOUSE_WALL = (66, 103, 178)
HOUSE_ROOF = (150, 40, 40)
HOUSE_DOOR = (240, 220, 160)
SHEEP_WOOL = (250, 250, 250)
SHEEP_HEAD = (40, 40, 40)
COIN_FACE = (247, 196, 40)
COIN_RIM = (180, 130, 10)
BLOCK_RED = (230, 90, 20)
BLOCK_WHITE = (255, 255, 255)
AGENT = (30, 110, 230)
AGENT_RIM = (255, 255, 255)
PATH = (200, 30, 200)
OUTLINE = (30, 30, 30)

AGENT_CHAR = "A"


# --------------------------------------------------------------------------- cells


def _as_cell(board: Board, cell: CellLike, what: str) -> tuple[int, int]:
    """``(row, col)`` from a state index or a ``(row, col)`` pair, validated against ``board``."""
    if isinstance(cell, (int, np.integer)) and not isinstance(cell, bool):
        s = int(cell)
        if not 0 <= s < board.n_states:
            raise ValueError(f"{what}: state {s} is outside 0..{board.n_states - 1}")
        return board.cell(s)
    try:
        r, c = (int(v) for v in cell)  # type: ignore[union-attr]
    except (TypeError, ValueError):
        raise ValueError(f"{what}: expected a state index or a (row, col) pair, got {cell!r}") from None
    if not (0 <= r < board.height and 0 <= c < board.width):
        raise ValueError(f"{what}: cell (row {r}, col {c}) is off the {board.height}x{board.width} board")
    return r, c


# --------------------------------------------------------------------------- text


def render_text(board: Board, agent: CellLike | None = None, last_action: str | None = None) -> str:
    """The board's text format (see :data:`delivery_env.board.TILE_CHARS`) with the agent as ``A``.

    Args:
        board: the board.
        agent: the agent's cell (state index or ``(row, col)``), or None.
        last_action: if given, a first line ``(<last_action>)`` as in Gymnasium's toy-text envs.

    Returns:
        One line per row, newline-terminated.
    """
    rows = [list(r) for r in board.to_strings()]
    if agent is not None:
        r, c = _as_cell(board, agent, "agent")
        rows[r][c] = AGENT_CHAR
    lines = ["".join(r) for r in rows]
    if last_action is not None:
        lines.insert(0, f"  ({last_action})")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- icons


def _coords(n: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Pixel-centre coordinates ``(y, x)`` in [0, 1] of an ``n × n`` grid."""
    t = (np.arange(n) + 0.5) / n
    return t[:, None], t[None, :]


def _disc(
    y: NDArray[np.float64], x: NDArray[np.float64], cy: float, cx: float, r: float, ry: float | None = None
) -> NDArray[np.bool_]:
    ry = r if ry is None else ry
    return ((y - cy) / ry) ** 2 + ((x - cx) / r) ** 2 <= 1.0


def _rect(
    y: NDArray[np.float64], x: NDArray[np.float64], y0: float, y1: float, x0: float, x1: float
) -> NDArray[np.bool_]:
    return (y >= y0) & (y <= y1) & (x >= x0) & (x <= x1)


def _layers(
    kind: str, y: NDArray[np.float64], x: NDArray[np.float64]
) -> list[tuple[NDArray[np.bool_], tuple[int, int, int]]]:
    """The icon of one tile kind as (mask, colour) layers, painted in order."""
    if kind == "goal":
        pole = _rect(y, x, 0.15, 0.88, 0.26, 0.32)
        # Triangular pennant from the pole's top to the right.
        flag = (x >= 0.32) & (y >= 0.15) & (y <= 0.55) & (np.abs(y - 0.35) <= 0.20 * (1 - (x - 0.32) / 0.50))
        base = _rect(y, x, 0.85, 0.90, 0.16, 0.44)
        return [(pole | base, POLE), (flag, FLAG)]
    if kind == "house":
        roof = (y >= 0.12) & (y <= 0.45) & (np.abs(x - 0.5) <= (y - 0.12) / 0.33 * 0.40)
        wall = _rect(y, x, 0.45, 0.88, 0.18, 0.82)
        door = _rect(y, x, 0.62, 0.88, 0.43, 0.57)
        return [(wall, HOUSE_WALL), (roof, HOUSE_ROOF), (door, HOUSE_DOOR)]
    if kind == "sheep":
        legs = _rect(y, x, 0.62, 0.85, 0.30, 0.36) | _rect(y, x, 0.62, 0.85, 0.56, 0.62)
        # Wool puffs (centre, radius); the outline is the same discs 0.03 larger.
        wool: list[tuple[float, float, float]] = [(0.50, 0.46, 0.24), (0.40, 0.36, 0.13)]
        wool += [(0.40, 0.56, 0.13), (0.58, 0.36, 0.12), (0.58, 0.56, 0.12), (0.48, 0.26, 0.12)]
        puffs = np.zeros_like(y * x, dtype=bool)
        outline = np.zeros_like(puffs)
        for cy, cx, r in wool:
            puffs |= _disc(y, x, cy, cx, r)
            outline |= _disc(y, x, cy, cx, r + 0.03)
        head = _disc(y, x, 0.44, 0.76, 0.11, ry=0.13)
        return [(legs, SHEEP_HEAD), (outline, OUTLINE), (puffs, SHEEP_WOOL), (head, SHEEP_HEAD)]
    if kind == "coin":
        rim = _disc(y, x, 0.5, 0.5, 0.30)
        face = _disc(y, x, 0.5, 0.5, 0.23)
        mark = _rect(y, x, 0.36, 0.64, 0.46, 0.54)
        return [(rim, COIN_RIM), (face, COIN_FACE), (mark, COIN_RIM)]
    if kind == "roadblock":
        board_ = _rect(y, x, 0.32, 0.58, 0.10, 0.90)
        stripes = board_ & (np.floor((x + y) / 0.14) % 2 == 0)
        legs = _rect(y, x, 0.58, 0.86, 0.20, 0.27) | _rect(y, x, 0.58, 0.86, 0.73, 0.80)
        frame = _rect(y, x, 0.30, 0.60, 0.08, 0.92)
        return [(legs | frame, OUTLINE), (board_, BLOCK_WHITE), (stripes, BLOCK_RED)]
    return []


_KIND = {
    Tile.BLANK: "blank",
    Tile.GOAL: "goal",
    Tile.HOUSE: "house",
    Tile.SHEEP: "sheep",
    Tile.COIN: "coin",
    Tile.ROADBLOCK: "roadblock",
    Tile.MUD: "blank",
    Tile.MUD_GOAL: "goal",
    Tile.MUD_HOUSE: "house",
    Tile.MUD_SHEEP: "sheep",
    Tile.MUD_COIN: "coin",
    Tile.MUD_ROADBLOCK: "roadblock",
}
_MUDDY = frozenset(
    {Tile.MUD, Tile.MUD_GOAL, Tile.MUD_HOUSE, Tile.MUD_SHEEP, Tile.MUD_COIN, Tile.MUD_ROADBLOCK}
)


def _downsample(img: NDArray[np.float64], ss: int) -> NDArray[np.float64]:
    n = img.shape[0] // ss
    out: NDArray[np.float64] = img.reshape(n, ss, n, ss, -1).mean(axis=(1, 3))
    return out


@lru_cache(maxsize=8)
def tile_images(cell_size: int = DEFAULT_CELL_SIZE) -> NDArray[np.uint8]:
    """``(12, c, c, 3)`` uint8: the picture of each tile kind (by code), without grid lines."""
    if cell_size < 8:
        raise ValueError(f"cell_size: expected at least 8 pixels, got {cell_size}")
    n = cell_size * _SUPERSAMPLE
    y, x = _coords(n)
    out = np.zeros((len(Tile), cell_size, cell_size, 3), dtype=np.uint8)
    for tile in Tile:
        img = np.empty((n, n, 3))
        img[:] = MUD if tile in _MUDDY else ROAD
        if tile in _MUDDY:
            # A few darker speckles so mud reads as a surface, not just a colour.
            speck = np.zeros((n, n), dtype=bool)
            for cy, cx in ((0.15, 0.2), (0.8, 0.15), (0.12, 0.85), (0.85, 0.8), (0.5, 0.9), (0.9, 0.5)):
                speck |= _disc(y, x, cy, cx, 0.05, ry=0.03)
            img[speck] = np.array(MUD) * 0.7
        for mask, colour in _layers(_KIND[tile], y, x):
            img[mask] = colour
        out[tile] = np.clip(np.rint(_downsample(img, _SUPERSAMPLE)), 0, 255).astype(np.uint8)
    out.flags.writeable = False
    return out


def _disc_coverage(cover: NDArray[np.float64], cy: float, cx: float, r: float) -> None:
    """Raise ``cover (H, W)`` to the anti-aliased coverage of a disc (centre, radius in pixels)."""
    h, w = cover.shape
    y0, y1 = max(0, int(cy - r - 2)), min(h, int(cy + r + 3))
    x0, x1 = max(0, int(cx - r - 2)), min(w, int(cx + r + 3))
    if y0 >= y1 or x0 >= x1:
        return
    yy = np.arange(y0, y1)[:, None] + 0.5
    xx = np.arange(x0, x1)[None, :] + 0.5
    alpha = np.clip(r + 0.5 - np.hypot(yy - cy, xx - cx), 0.0, 1.0)
    np.maximum(cover[y0:y1, x0:x1], alpha, out=cover[y0:y1, x0:x1])


def _blend(
    img: NDArray[np.uint8], cover: NDArray[np.float64], colour: tuple[int, int, int], opacity: float
) -> None:
    alpha = (cover * opacity)[..., None]
    img[:] = np.rint(img * (1 - alpha) + np.array(colour) * alpha).astype(np.uint8)


def _stamp_disc(img: NDArray[np.uint8], cy: float, cx: float, r: float, colour: tuple[int, int, int]) -> None:
    """Paint an opaque anti-aliased disc onto ``img`` in place (only its bounding box is touched)."""
    h, w = img.shape[:2]
    y0, y1 = max(0, int(cy - r - 2)), min(h, int(cy + r + 3))
    x0, x1 = max(0, int(cx - r - 2)), min(w, int(cx + r + 3))
    if y0 >= y1 or x0 >= x1:
        return
    cover = np.zeros((y1 - y0, x1 - x0))
    _disc_coverage(cover, cy - y0, cx - x0, r)
    _blend(img[y0:y1, x0:x1], cover, colour, 1.0)


def _draw_path(img: NDArray[np.uint8], cells: list[tuple[int, int]], c: int) -> None:
    """A translucent line through the centres of ``cells`` (consecutive cells joined), a dot at each."""
    centres = [((r + 0.5) * c, (q + 0.5) * c) for r, q in cells]
    width = max(1.5, c / 16)
    cover = np.zeros(img.shape[:2])
    for (y0, x0), (y1, x1) in itertools.pairwise(centres):
        steps = max(2, int(np.hypot(y1 - y0, x1 - x0) / (width / 2)) + 1)
        for t in np.linspace(0.0, 1.0, steps):
            _disc_coverage(cover, y0 + t * (y1 - y0), x0 + t * (x1 - x0), width)
    for y0, x0 in centres:
        _disc_coverage(cover, y0, x0, width * 1.7)
    _blend(img, cover, PATH, 0.6)


def render_board(
    board: Board,
    agent: CellLike | None = None,
    path: Sequence[CellLike] | None = None,
    cell_size: int = DEFAULT_CELL_SIZE,
) -> NDArray[np.uint8]:
    """Draw ``board`` as an RGB picture.

    Args:
        board: the board.
        agent: the agent's cell (state index or ``(row, col)``), drawn as a blue disc; None for none.
        path: a sequence of cells (e.g. a segment's states) drawn as a translucent magenta line through
            the cell centres; None for none.
        cell_size: pixels per cell (default 48).

    Returns:
        ``(H · cell_size + 1, W · cell_size + 1, 3)`` uint8 image (the extra pixel closes the grid).
    """
    c = int(cell_size)
    tiles = tile_images(c)  # (12, c, c, 3)
    h, w = board.shape
    img = tiles[board.tiles.astype(np.int64)]  # (H, W, c, c, 3)
    img = img.transpose(0, 2, 1, 3, 4).reshape(h * c, w * c, 3)
    out = np.empty((h * c + 1, w * c + 1, 3), dtype=np.uint8)
    out[:-1, :-1] = img
    out[::c, :] = GRID
    out[:, ::c] = GRID
    if path is not None:
        cells = [_as_cell(board, p, f"path[{i}]") for i, p in enumerate(path)]
        if cells:
            _draw_path(out, cells, c)
    if agent is not None:
        r, q = _as_cell(board, agent, "agent")
        cy, cx = (r + 0.5) * c, (q + 0.5) * c
        _stamp_disc(out, cy, cx, 0.36 * c, AGENT_RIM)
        _stamp_disc(out, cy, cx, 0.29 * c, AGENT)
    return out


# --------------------------------------------------------------------------- PNG


def encode_png(image: NDArray[np.uint8]) -> bytes:
    """The bytes of a PNG file holding an ``(H, W, 3)`` (RGB) or ``(H, W, 4)`` (RGBA) uint8 image."""
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] not in (3, 4):
        raise ValueError(f"image: expected a uint8 array of shape (H, W, 3|4), got {img.dtype} {img.shape}")
    h, w, ch = img.shape
    raw = np.concatenate([np.zeros((h, 1), dtype=np.uint8), img.reshape(h, w * ch)], axis=1).tobytes()

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data))
            + kind
            + data
            + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
        )

    header = struct.pack(">IIBBBBB", w, h, 8, 2 if ch == 3 else 6, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(raw, 9))
        + chunk(b"IEND", b"")
    )


def write_png(path: str | os.PathLike[str], image: NDArray[np.uint8]) -> None:
    """Write ``image`` (see :func:`encode_png`) to ``path`` atomically (temp file + rename)."""
    path = Path(path)
    data = encode_png(image)
    write_atomic(path, data)
