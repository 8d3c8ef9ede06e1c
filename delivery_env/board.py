"""Boards of the delivery domain: the 12 cell kinds, their reward features, and file formats.

This module holds the **one** tile enum and the **one** tile→feature table of the package
(thesis §3.1, SPEC §6). Movement rules live in :mod:`delivery_env.mdp`.
"""

from __future__ import annotations

import enum
import json
import os
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
from numpy.typing import NDArray

from delivery_env._io import write_atomic

FEATURE_NAMES: tuple[str, ...] = ("gas", "goal", "sheep", "coin", "roadblock", "mud")
"""Names of the K = 6 transition features, in order."""

N_FEATURES = len(FEATURE_NAMES)

DELIVERY_REWARD_WEIGHTS: NDArray[np.float64] = np.array([-1.0, 50.0, -50.0, 1.0, -1.0, -2.0])
"""The true reward weights of the delivery task, ``(gas, goal, sheep, coin, roadblock, mud)``."""
DELIVERY_REWARD_WEIGHTS.flags.writeable = False

#: Features that survive when a move bumps (edge of the grid or a house): only gas and mud.
BUMP_MASK: NDArray[np.float64] = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 1.0])
BUMP_MASK.flags.writeable = False


class Tile(enum.IntEnum):
    """The 12 cell kinds, numbered by the published integer codes (SPEC §6)."""

    BLANK = 0
    GOAL = 1
    HOUSE = 2
    SHEEP = 3
    COIN = 4
    ROADBLOCK = 5
    MUD = 6
    MUD_GOAL = 7
    MUD_HOUSE = 8
    MUD_SHEEP = 9
    MUD_COIN = 10
    MUD_ROADBLOCK = 11

    @property
    def char(self) -> str:
        """The one-character spelling of this tile in the text format."""
        return TILE_CHARS[self]

    @property
    def is_terminal(self) -> bool:
        """Entering this cell ends the episode (goal or sheep, on mud or not)."""
        return self in TERMINAL_TILES

    @property
    def is_blocking(self) -> bool:
        """The agent cannot enter this cell (a house, on mud or not)."""
        return self in BLOCKING_TILES

    @property
    def is_goal(self) -> bool:
        return self in (Tile.GOAL, Tile.MUD_GOAL)


#: Text format: one character per cell. Mud versions are the lower-case letters (mud itself is ``~``).
TILE_CHARS: dict[Tile, str] = {
    Tile.BLANK: ".",
    Tile.GOAL: "G",
    Tile.HOUSE: "H",
    Tile.SHEEP: "S",
    Tile.COIN: "C",
    Tile.ROADBLOCK: "R",
    Tile.MUD: "~",
    Tile.MUD_GOAL: "g",
    Tile.MUD_HOUSE: "h",
    Tile.MUD_SHEEP: "s",
    Tile.MUD_COIN: "c",
    Tile.MUD_ROADBLOCK: "r",
}
CHAR_TILES: dict[str, Tile] = {c: t for t, c in TILE_CHARS.items()}

TERMINAL_TILES = frozenset({Tile.GOAL, Tile.SHEEP, Tile.MUD_GOAL, Tile.MUD_SHEEP})
BLOCKING_TILES = frozenset({Tile.HOUSE, Tile.MUD_HOUSE})

# The one tile -> feature table: the features of a transition that *enters* the cell.
# Columns: gas, goal, sheep, coin, roadblock, mud. Houses cannot be entered (all zero).
_ENTER = {
    Tile.BLANK: (1, 0, 0, 0, 0, 0),
    Tile.GOAL: (0, 1, 0, 0, 0, 0),
    Tile.HOUSE: (0, 0, 0, 0, 0, 0),
    Tile.SHEEP: (0, 0, 1, 0, 0, 0),
    Tile.COIN: (1, 0, 0, 1, 0, 0),
    Tile.ROADBLOCK: (1, 0, 0, 0, 1, 0),
    Tile.MUD: (0, 0, 0, 0, 0, 1),
    Tile.MUD_GOAL: (0, 1, 0, 0, 0, 0),
    Tile.MUD_HOUSE: (0, 0, 0, 0, 0, 0),
    Tile.MUD_SHEEP: (0, 0, 1, 0, 0, 0),
    Tile.MUD_COIN: (0, 0, 0, 1, 0, 1),
    Tile.MUD_ROADBLOCK: (0, 0, 0, 0, 1, 1),
}
ENTER_FEATURES: NDArray[np.float64] = np.array([_ENTER[t] for t in Tile], dtype=np.float64)
"""``(12, K)``: row ``code`` is φ of a transition that enters a cell of that kind."""
ENTER_FEATURES.flags.writeable = False

TERMINAL_BY_CODE: NDArray[np.bool_] = np.array([t.is_terminal for t in Tile])
BLOCKING_BY_CODE: NDArray[np.bool_] = np.array([t.is_blocking for t in Tile])
TERMINAL_BY_CODE.flags.writeable = False
BLOCKING_BY_CODE.flags.writeable = False


class BoardError(ValueError):
    """A board that cannot be used: the message says where and what was expected."""


@dataclass(frozen=True, eq=False)
class Board:
    """A frozen grid of tiles. ``tiles[row, col]`` is a :class:`Tile` code; row 0 is the top row.

    Build one with :meth:`from_strings` (one character a cell, see :data:`TILE_CHARS`),
    :meth:`from_codes` (the published integer codes), :meth:`load` (JSON or text file) or
    :func:`delivery_task` (the thesis' 10 × 10 task).
    """

    tiles: NDArray[np.int8]
    """``(H, W)`` read-only array of tile codes."""
    name: str = "board"

    def __post_init__(self) -> None:
        tiles = np.asarray(self.tiles)
        if tiles.ndim != 2 or tiles.shape[0] == 0 or tiles.shape[1] == 0:
            raise BoardError(f"board {self.name!r}: expected a non-empty 2-D grid, got shape {tiles.shape}")
        if not np.issubdtype(tiles.dtype, np.integer):
            raise BoardError(f"board {self.name!r}: expected integer tile codes, got dtype {tiles.dtype}")
        bad = (tiles < 0) | (tiles >= len(Tile))
        if bad.any():
            r, c = np.argwhere(bad)[0]
            raise BoardError(
                f"board {self.name!r}: unknown tile code {int(tiles[r, c])} at (row {r}, col {c}); "
                f"expected 0..{len(Tile) - 1}"
            )
        tiles = tiles.astype(np.int8, copy=True)
        tiles.flags.writeable = False
        object.__setattr__(self, "tiles", tiles)
        if not np.isin(tiles, [Tile.GOAL, Tile.MUD_GOAL]).any():
            raise BoardError(f"board {self.name!r}: has no goal cell (expected at least one 'G' or 'g')")
        if not self.start_mask.any():
            raise BoardError(
                f"board {self.name!r}: has no start cell (every cell is a house, a goal or a sheep)"
            )

    # ----------------------------------------------------------------- properties
    @property
    def shape(self) -> tuple[int, int]:
        """``(height, width)``."""
        return (int(self.tiles.shape[0]), int(self.tiles.shape[1]))

    @property
    def height(self) -> int:
        return self.shape[0]

    @property
    def width(self) -> int:
        return self.shape[1]

    @property
    def n_states(self) -> int:
        return self.height * self.width

    @property
    def terminal_mask(self) -> NDArray[np.bool_]:
        """``(H, W)``: goal and sheep cells."""
        return TERMINAL_BY_CODE[self.tiles]

    @property
    def blocking_mask(self) -> NDArray[np.bool_]:
        """``(H, W)``: house cells."""
        return BLOCKING_BY_CODE[self.tiles]

    @property
    def start_mask(self) -> NDArray[np.bool_]:
        """``(H, W)``: cells an episode may start in (neither terminal nor a house)."""
        return ~(self.terminal_mask | self.blocking_mask)

    def state(self, row: int, col: int) -> int:
        """State index of a cell: ``row * width + col``."""
        if not (0 <= row < self.height and 0 <= col < self.width):
            raise BoardError(f"cell (row {row}, col {col}) is off the {self.height}x{self.width} board")
        return int(np.ravel_multi_index((row, col), self.shape))

    def cell(self, state: int) -> tuple[int, int]:
        """``(row, col)`` of a state index."""
        if not 0 <= state < self.n_states:
            raise BoardError(f"state {state} is outside 0..{self.n_states - 1}")
        r, c = np.unravel_index(state, self.shape)
        return int(r), int(c)

    def count(self, tile: Tile) -> int:
        return int((self.tiles == tile).sum())

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Board) and np.array_equal(self.tiles, other.tiles)

    def __hash__(self) -> int:
        return hash((self.shape, self.tiles.tobytes()))

    def __str__(self) -> str:
        return "\n".join(self.to_strings())

    # ----------------------------------------------------------------- formats
    @classmethod
    def from_strings(cls, rows: Sequence[str] | str, name: str = "board") -> Board:
        """Parse the text format: one row a line (or list item), one character a cell."""
        if isinstance(rows, str):
            rows = [line.strip() for line in rows.strip().splitlines()]
        rows = [r for r in rows if r != ""]
        if not rows:
            raise BoardError(f"board {name!r}: no rows")
        width = len(rows[0])
        codes = np.zeros((len(rows), width), dtype=np.int8)
        for r, line in enumerate(rows):
            if len(line) != width:
                raise BoardError(
                    f"board {name!r}: ragged rows: row {r} has {len(line)} cells, expected {width} (as row 0)"
                )
            for c, ch in enumerate(line):
                if ch not in CHAR_TILES:
                    raise BoardError(
                        f"board {name!r}: unknown character {ch!r} at (row {r}, col {c}); "
                        f"expected one of {''.join(CHAR_TILES)!r}"
                    )
                codes[r, c] = CHAR_TILES[ch]
        return cls(codes, name=name)

    def to_strings(self) -> list[str]:
        """The text format, one string a row."""
        return ["".join(Tile(int(v)).char for v in row) for row in self.tiles]

    @classmethod
    def from_codes(cls, codes: Iterable[Iterable[int]] | NDArray[np.integer], name: str = "board") -> Board:
        """From rows of the published integer codes (0 blank … 11 mud+road block)."""
        rows = [list(r) for r in codes]
        if not rows:
            raise BoardError(f"board {name!r}: no rows")
        widths = {len(r) for r in rows}
        if len(widths) != 1:
            bad = next(i for i, r in enumerate(rows) if len(r) != len(rows[0]))
            raise BoardError(
                f"board {name!r}: ragged rows: row {bad} has {len(rows[bad])} cells, expected {len(rows[0])}"
            )
        arr = np.asarray(rows)
        if arr.dtype.kind == "f":
            if not np.all(np.isfinite(arr)) or not np.all(arr == np.round(arr)):
                raise BoardError(f"board {name!r}: tile codes must be whole numbers")
            arr = arr.astype(np.int64)
        return cls(arr, name=name)

    def to_json_dict(self) -> dict[str, object]:
        return {"name": self.name, "rows": self.to_strings()}

    @classmethod
    def from_json_dict(cls, data: object, name: str = "board") -> Board:
        """Accepts ``{"rows": [...strings...]}`` or ``{"board": [[codes]]}`` (the reference MDP files)."""
        if not isinstance(data, dict):
            raise BoardError(f"board {name!r}: expected a JSON object, got {type(data).__name__}")
        name = str(data.get("name", name))
        if "rows" in data:
            rows = data["rows"]
            if not isinstance(rows, list) or not all(isinstance(r, str) for r in rows):
                raise BoardError(f"board {name!r}: 'rows' must be a list of strings")
            return cls.from_strings(rows, name=name)
        if "board" in data:
            return cls.from_codes(data["board"], name=name)
        raise BoardError(f"board {name!r}: expected a 'rows' (text) or 'board' (integer codes) field")

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write as JSON (``.json``) or text (anything else), atomically."""
        path = Path(path)
        text = (
            json.dumps(self.to_json_dict(), indent=1) + "\n" if path.suffix == ".json" else str(self) + "\n"
        )
        write_atomic(path, text.encode())

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Board:
        """Read a board from a JSON file (``.json``) or a text file (one character a cell)."""
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as e:
            raise BoardError(f"{path}: cannot read board file ({e.strerror})") from None
        if path.suffix == ".json":
            try:
                data = json.loads(text)
            except json.JSONDecodeError as e:
                raise BoardError(f"{path}: not valid JSON (line {e.lineno}: {e.msg})") from None
            try:
                return cls.from_json_dict(data, name=path.stem)
            except BoardError as e:
                raise BoardError(f"{path}: {e}") from None
        try:
            return cls.from_strings(text, name=path.stem)
        except BoardError as e:
            raise BoardError(f"{path}: {e}") from None


def delivery_task() -> Board:
    """The thesis' 10 × 10 delivery task (Fig. 3), used for all the human data."""
    text = resources.files("delivery_env").joinpath("data/delivery_task.txt").read_text()
    return Board.from_strings(text, name="delivery_task")
