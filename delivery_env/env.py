"""The delivery domain as a Gymnasium environment (thesis §3.1)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Literal, SupportsFloat, get_args

import gymnasium as gym
import numpy as np
import scipy.sparse as sp
from gymnasium import spaces
from numpy.typing import NDArray

from delivery_env.board import DELIVERY_REWARD_WEIGHTS, Board, Tile, delivery_task
from delivery_env.mdp import ACTION_NAMES, N_ACTIONS, DeliveryMDP, compile_board
from delivery_env.rendering import DEFAULT_CELL_SIZE, render_board, render_text

ObservationMode = Literal["index", "coordinates", "local_image", "board_image"]
OBSERVATION_MODES: tuple[str, ...] = get_args(ObservationMode)
N_TILE_CHANNELS = len(Tile)
"""One-hot channels of the image observations: one per :class:`~delivery_env.board.Tile` code (then one
extra: *off the board* for ``"local_image"``, *agent* for ``"board_image"``)."""
DEFAULT_VIEW_SIZE = 5
RENDER_EXTRA_HINT = 'pip install "regret-rlhf[render]"'


class RenderDependencyError(gym.error.DependencyNotInstalled, ImportError):
    """``render_mode="human"`` without pygame (both a Gymnasium ``DependencyNotInstalled`` and an
    ``ImportError``)."""


def _as_board(board: Board | str | os.PathLike[str] | None) -> Board:
    if board is None:
        return delivery_task()
    if isinstance(board, Board):
        return board
    if isinstance(board, (str, os.PathLike)):
        return Board.load(Path(board))  # BoardError (a ValueError) names the file and the problem
    raise TypeError(
        f"board: expected a delivery_env.Board or a path to a board file (.json or text), "
        f"got {type(board).__name__}"
    )


class _Observations:
    """The observation of each tabular state for one observation mode (vectorised over states)."""

    def __init__(self, board: Board, mode: str, view_size: int) -> None:
        self.mode = mode
        h, w = board.shape
        self.n_states = board.n_states
        rows, cols = np.divmod(np.arange(self.n_states), w)
        self.rows, self.cols = rows, cols
        self.image_shape: tuple[int, int, int] | None = None
        if mode == "index":
            self.space: spaces.Space[Any] = spaces.Discrete(self.n_states)
            return
        if mode == "coordinates":
            table = np.stack([rows / max(h - 1, 1), cols / max(w - 1, 1)], axis=1).astype(np.float32)
            self.table = table
            self.space = spaces.Box(0.0, 1.0, shape=(2,), dtype=np.float32)
            return
        one_hot = (board.tiles[None] == np.arange(N_TILE_CHANNELS, dtype=np.int8)[:, None, None]).astype(
            np.float32
        )  # (12, H, W)
        if mode == "local_image":
            r = view_size // 2
            padded = np.zeros((N_TILE_CHANNELS + 1, h + 2 * r, w + 2 * r), dtype=np.float32)
            padded[N_TILE_CHANNELS] = 1.0  # off the board ...
            padded[N_TILE_CHANNELS, r : r + h, r : r + w] = 0.0  # ... except the board itself
            padded[:N_TILE_CHANNELS, r : r + h, r : r + w] = one_hot
            self.padded = padded
            self.view = view_size
            self.image_shape = (N_TILE_CHANNELS + 1, view_size, view_size)
        else:  # board_image
            self.one_hot = one_hot
            self.image_shape = (N_TILE_CHANNELS + 1, h, w)
        self.space = spaces.Box(0.0, 1.0, shape=(int(np.prod(self.image_shape)),), dtype=np.float32)

    def __call__(self, states: NDArray[np.int64]) -> NDArray[Any]:
        """``(n, *space.shape)``: the observations of ``states (n,)``."""
        if self.mode == "index":
            return states.astype(np.int64)
        if self.mode == "coordinates":
            return self.table[states]
        n = states.shape[0]
        assert self.image_shape is not None
        if self.mode == "local_image":
            k = np.arange(self.view)
            r_idx = self.rows[states][:, None] + k[None, :]  # (n, k): padded rows of the window
            c_idx = self.cols[states][:, None] + k[None, :]
            window = self.padded[:, r_idx[:, :, None], c_idx[:, None, :]]  # (C, n, k, k)
            return np.ascontiguousarray(np.moveaxis(window, 0, 1)).reshape(n, -1)
        out = np.zeros((n, *self.image_shape), dtype=np.float32)
        out[:, :N_TILE_CHANNELS] = self.one_hot
        out[np.arange(n), N_TILE_CHANNELS, self.rows[states], self.cols[states]] = 1.0
        return out.reshape(n, -1)

    def one(self, state: int) -> Any:
        if self.mode == "index":
            return int(state)
        return self(np.array([state]))[0]


class DeliveryEnv(gym.Env[Any, np.int64]):
    """
    ## Description

    The delivery domain of Hatgis-Kessell's thesis (§3.1) and Knox et al. (2022): a taxi-like grid
    world in which the agent drives to a destination (the flag), avoids sheep, may pick up coins,
    and is slowed by road blocks and mud. By default the environment is the thesis' 10 × 10
    **delivery task** (Fig. 3), the board on which all the published human preferences were
    collected; any :class:`~delivery_env.board.Board` can be passed instead.

    Cell kinds (text format character in brackets; lower case = the same on mud):
    blank ``.``, goal ``G``, house ``H``, sheep ``S``, coin ``C``, road block ``R``, mud ``~``,
    mud+goal ``g``, mud+house ``h``, mud+sheep ``s``, mud+coin ``c``, mud+road block ``r``.

    ```python
    import gymnasium as gym
    import delivery_env  # registers the ids

    env = gym.make("delivery_env/Delivery-v0")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(3)  # right
    info["features"]  # φ(s, a, s') = (gas, goal, sheep, coin, roadblock, mud)
    env.unwrapped.transition_matrix  # (S, A, S) for planning
    ```

    ## Action Space

    `Discrete(4)`:

    | action | meaning |
    |---|---|
    | 0 | up (row − 1) |
    | 1 | down (row + 1) |
    | 2 | left (col − 1) |
    | 3 | right (col + 1) |

    A move off the grid or into a house leaves the agent where it is (a *bump*). With `slip = p > 0`
    the chosen move happens with probability `1 − p` and each other direction with probability `p / 3`.

    ## Observation Space

    Chosen by `observation=` (every mode reports the tabular state in `info["state"]`, and
    `env.unwrapped.state_observations()` gives the `(S, ...)` observation of every state, so a policy
    over any of them can be projected onto the tabular states and evaluated exactly):

    | `observation` | space | value |
    |---|---|---|
    | `"index"` (default) | `Discrete(H · W)` | the agent's cell as `row · W + col` (row 0 at the top) |
    | `"coordinates"` | `Box(0, 1, (2,), float32)` | `(row / (H − 1), col / (W − 1))` |
    | `"local_image"` | `Box(0, 1, (13 · k · k,), float32)` | the `k × k` cells around the agent (`k = view_size`, odd, default 5), one channel per tile code plus an *off the board* channel |
    | `"board_image"` | `Box(0, 1, (13 · H · W,), float32)` | the whole board, one channel per tile code, plus an *agent* channel |

    The images are one-hot and flattened in channels-first order: `obs.reshape(env.unwrapped.
    observation_image_shape)` is the `(13, k, k)` or `(13, H, W)` image (channel `c < 12` marks the
    cells of tile code `c`). They are flat so that Stable-Baselines3's MLP policies and `check_env`
    take them (SB3 treats 3-D boxes as uint8 pictures of at least 36 × 36 pixels). A local view does not
    show where on the board the agent is: cells with the same surroundings look the same.
    The delivery task has 100 states.

    ## Rewards

    The reward is linear in six transition features, `r = φ(s, a, s')ᵀ w`, with
    `φ = (gas, goal, sheep, coin, roadblock, mud)`; `info["features"]` holds φ of every step. Entering a
    cell collects that cell's features: blank → gas, goal → goal, sheep → sheep, coin → gas + coin,
    road block → gas + roadblock, mud → mud (instead of gas), and on mud: goal → goal, sheep → sheep,
    coin → coin + mud, road block → roadblock + mud. A bump costs only the gas (or, standing on mud, the
    mud) part of the current cell; coins and road blocks are never re-collected and never disappear.

    The delivery task's weights are `w = (−1, +50, −50, +1, −1, −2)`: a step costs −1 (−2 into mud),
    a coin cancels the step's cost, a road block costs −2, the goal pays +50 and a sheep −50.

    ## Starting State

    Uniform over the cells that are neither terminal nor a house (92 cells in the delivery task),
    drawn with `self.np_random`. `reset(options={"start_state": s})` starts in the given state instead
    (it must be such a cell).

    ## Episode End

    * Termination: the agent enters a goal or a sheep cell (`terminated=True`; the entering reward is
      paid). The terminal cell is then an absorbing state: further steps stay there with zero features
      and zero reward, and keep reporting `terminated=True`.
    * Truncation: the registered ids wrap the env in `TimeLimit(max_episode_steps=1000)`, the episode
      length of the reference's Q-learning.

    ## Arguments

    ```python
    gym.make("delivery_env/Delivery-v0", board=None, reward_weights=None, slip=0.0, render_mode=None,
             observation="index", view_size=5)
    gym.make("delivery_env/RandomDelivery-v0", board_seed=0, shape=None, p_house=0.0, p_mud=0.0,
             slip=0.0, render_mode=None, observation="index", view_size=5)
    ```

    * `board`: a :class:`~delivery_env.board.Board`, or the path of a board file (`.json`, or text with
      one character a cell, see :meth:`delivery_env.board.Board.load`); default: the delivery task.
    * `reward_weights`: `(6,)` weights over the features (default: the delivery task's).
    * `slip`: probability that a move goes in a uniformly random *other* direction (default 0).
    * `render_mode`: `"ansi"` (the text board with the agent as `A`), `"rgb_array"` (a picture,
      48 pixels a cell, see :func:`delivery_env.rendering.render_board`) or `"human"` (a pygame window
      updated on every `reset`/`step`; it needs the optional extra `pip install "regret-rlhf[render]"`,
      and says so with an `ImportError` otherwise). `gymnasium.wrappers.HumanRendering(gym.make(id,
      render_mode="rgb_array"))` shows the picture in a pygame window too.
    * `observation`, `view_size`: see Observation Space.
    * `board_seed` (RandomDelivery only): seed of :func:`delivery_env.generator.generate_random_board`
      (the board and its reward weights; episodes are seeded by `reset(seed=...)`, and `seed=` is
      refused with that explanation); `shape` (e.g. `(100, 100)`), `p_house`, `p_mud` are passed on to
      it.

    The compiled MDP is available on `env.unwrapped`: `mdp` (:class:`~delivery_env.mdp.DeliveryMDP`),
    `board`, `transition_matrix (S, A, S)`, `feature_matrix (S, A, S, K)`, `reward_weights (K,)`,
    `reward_matrix (S, A)`, `terminal_mask (S,)`, `initial_state_dist (S,)` (all read-only; the dense
    ones are built on first access, so large boards should use `transition_sparse (S·A, S)`).

    ## Version History

    * v0: initial version; `observation=` modes, board files, and the `[render]` extra added without a
      version bump (the default behaviour is unchanged). Deviation from the authors' code: the mud+coin cell's features are coin +
      mud on every code path (one of the reference's three tile tables gave it zero features).
    """

    metadata = {"render_modes": ["human", "ansi", "rgb_array"], "render_fps": 4}  # noqa: RUF012

    def __init__(
        self,
        board: Board | str | os.PathLike[str] | None = None,
        reward_weights: NDArray[np.float64] | None = None,
        slip: float = 0.0,
        render_mode: str | None = None,
        observation: ObservationMode = "index",
        view_size: int = DEFAULT_VIEW_SIZE,
    ) -> None:
        board = _as_board(board)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode: expected None or one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        if render_mode == "human":
            try:
                import pygame  # noqa: F401
            except ImportError:
                raise RenderDependencyError(
                    f'render_mode="human" needs pygame, which is not installed: {RENDER_EXTRA_HINT} '
                    '(or use render_mode="ansi" for the text board, "rgb_array" for a picture)'
                ) from None
        if observation not in OBSERVATION_MODES:
            raise ValueError(f"observation: expected one of {OBSERVATION_MODES}, got {observation!r}")
        if isinstance(view_size, bool) or not isinstance(view_size, (int, np.integer)) or view_size < 1:
            raise ValueError(f"view_size: expected an odd integer >= 1, got {view_size!r}")
        if view_size % 2 == 0:
            raise ValueError(f"view_size: expected an odd integer (the agent in the middle), got {view_size}")
        weights = DELIVERY_REWARD_WEIGHTS if reward_weights is None else reward_weights
        self.mdp: DeliveryMDP = compile_board(board, weights, slip=slip)
        self.board: Board = board
        self.render_mode = render_mode
        self.observation_mode: ObservationMode = observation
        self._observe = _Observations(board, observation, int(view_size))
        self.observation_space = self._observe.space
        self.action_space = spaces.Discrete(N_ACTIONS)
        self._start_states = np.flatnonzero(self.mdp.initial_state_dist > 0)
        self._state: int | None = None
        self._last_action: int | None = None
        self._window: Any = None
        self._clock: Any = None

    # ----------------------------------------------------------------- compiled arrays
    @property
    def transition_matrix(self) -> NDArray[np.float64]:
        """``(S, A, S)``: ``P(s' | s, a)`` (dense, built on first access)."""
        return self.mdp.transition_matrix

    @property
    def transition_sparse(self) -> sp.csr_matrix:
        """``(S·A, S)`` sparse ``P(s' | s, a)`` (row ``s · A + a``): what large boards plan with."""
        return self.mdp.transition_sparse

    @property
    def feature_matrix(self) -> NDArray[np.float64]:
        """``(S, A, S, K)``: φ(s, a, s') (dense, built on first access)."""
        return self.mdp.feature_matrix

    @property
    def reward_weights(self) -> NDArray[np.float64]:
        """``(K,)``: the true reward weights."""
        return self.mdp.reward_weights

    @property
    def reward_matrix(self) -> NDArray[np.float64]:
        """``(S, A)``: expected reward ``E[φ(s, a, s')ᵀ w]``."""
        return self.mdp.reward_matrix

    @property
    def terminal_mask(self) -> NDArray[np.bool_]:
        """``(S,)``: terminal (absorbing) states."""
        return self.mdp.terminal_mask

    @property
    def initial_state_dist(self) -> NDArray[np.float64]:
        """``(S,)``: D0, uniform over cells that are neither terminal nor a house."""
        return self.mdp.initial_state_dist

    @property
    def state(self) -> int | None:
        """The agent's current state (None before the first reset)."""
        return self._state

    @property
    def observation_image_shape(self) -> tuple[int, int, int] | None:
        """``(C, rows, cols)`` of the image modes (``obs.reshape`` to it); None for index/coordinates."""
        return self._observe.image_shape

    def start_state_options(self, state: int) -> dict[str, Any]:
        """The ``reset`` options that start an episode in ``state`` (``rlhf.rollouts.StartStateEnv``).

        Raises:
            ValueError: if ``state`` is not a start cell (terminal, a house, or off the board).
        """
        return {"start_state": self._check_start(state)}

    def state_observations(self, states: NDArray[np.integer] | None = None) -> NDArray[Any]:
        """The observation of each tabular state, ``(n, *observation_space.shape)``.

        Args:
            states: ``(n,)`` state indices (default: all ``S`` states, in order; for ``"board_image"`` on
                a large board that is ``S · 13 · S`` floats, so pass chunks of states).

        Returns:
            Row ``i`` is what ``reset``/``step`` return when the agent is in ``states[i]`` (int64
            indices for ``"index"``, float32 rows otherwise).
        """
        n = self.board.n_states
        idx = np.arange(n) if states is None else np.asarray(states)
        if idx.ndim != 1 or (idx.size and not np.issubdtype(idx.dtype, np.integer)):
            raise ValueError(f"states: expected a 1-D array of state indices, got {idx.dtype} {idx.shape}")
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise ValueError(f"states: indices must lie in 0..{n - 1}, got {idx.min()}..{idx.max()}")
        return self._observe(idx.astype(np.int64))

    # ----------------------------------------------------------------- API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        super().reset(seed=seed)
        if options is not None:
            unknown = sorted(set(options) - {"start_state"})
            if unknown:
                raise ValueError(f"options: unknown key(s) {unknown}; expected only 'start_state'")
        start = None if options is None else options.get("start_state")
        if start is None:
            s = int(self.np_random.choice(self._start_states))
        else:
            s = self._check_start(start)
        self._state = s
        self._last_action = None
        if self.render_mode == "human":
            self.render()
        return self._observe.one(s), self._info(s)

    def step(self, action: int | np.integer[Any]) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._state is None:
            raise RuntimeError("DeliveryEnv.step() called before reset(); call env.reset() first")
        a = self._check_action(action)
        s = self._state
        probs = self.mdp.next_probs[s, a]
        branch = 0 if probs.shape[0] == 1 else int(self.np_random.choice(probs.shape[0], p=probs))
        s2 = int(self.mdp.next_states[s, a, branch])
        features = np.array(self.mdp.next_features[s, a, branch], dtype=np.float64)
        reward = float(features @ self.mdp.reward_weights)
        terminated = bool(self.mdp.terminal_mask[s2])
        self._state = s2
        self._last_action = a
        info = self._info(s2)
        info["features"] = features
        if self.render_mode == "human":
            self.render()
        return self._observe.one(s2), reward, terminated, False, info

    def render(self) -> str | NDArray[np.uint8] | None:
        if self.render_mode is None:
            gym.logger.warn(
                "You are calling render method without specifying any render mode. "
                'You can specify the render_mode at initialization, e.g. gym.make(id, render_mode="rgb_array")'
            )
            return None
        last = None if self._last_action is None else ACTION_NAMES[self._last_action].capitalize()
        if self.render_mode == "ansi":
            return render_text(self.board, self._state, last_action=last)
        if self.render_mode == "rgb_array":
            return render_board(self.board, agent=self._state, cell_size=DEFAULT_CELL_SIZE)
        self._show()  # "human"
        return None

    def close(self) -> None:
        if self._window is not None:
            import pygame

            pygame.display.quit()
            pygame.quit()
            self._window = None
            self._clock = None

    # ----------------------------------------------------------------- helpers
    def _info(self, s: int) -> dict[str, Any]:
        r, c = self.board.cell(s)
        return {"state": s, "cell": (r, c), "tile": Tile(int(self.board.tiles[r, c])).name.lower()}

    def _check_action(self, action: Any) -> int:
        a = np.asarray(action)
        if a.shape != () or not np.issubdtype(a.dtype, np.integer) or not 0 <= int(a) < N_ACTIONS:
            raise ValueError(
                f"action: expected an integer in 0..{N_ACTIONS - 1} (0 up, 1 down, 2 left, 3 right), got {action!r}"
            )
        return int(a)

    def _check_start(self, start: Any) -> int:
        s = np.asarray(start)
        n = self.board.n_states
        if s.shape != () or not np.issubdtype(s.dtype, np.integer) or not 0 <= int(s) < n:
            raise ValueError(f"options['start_state']: expected a state index in 0..{n - 1}, got {start!r}")
        s_int = int(s)
        if self.mdp.initial_state_dist[s_int] == 0:
            r, c = self.board.cell(s_int)
            kind = Tile(int(self.board.tiles[r, c])).name.lower()
            raise ValueError(
                f"options['start_state']: state {s_int} (row {r}, col {c}) is a {kind} cell; expected a cell "
                "that is neither terminal nor a house"
            )
        return s_int

    def _show(self) -> None:
        """``"human"`` mode: a pygame window (pygame's presence is checked in ``__init__``)."""
        import pygame

        image = render_board(self.board, agent=self._state, cell_size=DEFAULT_CELL_SIZE)
        if self._window is None:
            pygame.init()
            pygame.display.init()
            pygame.display.set_caption("delivery_env")
            self._window = pygame.display.set_mode((image.shape[1], image.shape[0]))
            self._clock = pygame.time.Clock()
        surface = pygame.surfarray.make_surface(np.transpose(image, (1, 0, 2)))
        self._window.blit(surface, (0, 0))
        pygame.event.pump()
        pygame.display.flip()
        self._clock.tick(self.metadata["render_fps"])


def make_random_delivery_env(
    board_seed: int = 0,
    slip: float = 0.0,
    render_mode: str | None = None,
    *,
    shape: tuple[int, int] | None = None,
    p_house: float = 0.0,
    p_mud: float = 0.0,
    observation: ObservationMode = "index",
    view_size: int = DEFAULT_VIEW_SIZE,
    **unexpected: Any,
) -> DeliveryEnv:
    """A :class:`DeliveryEnv` on a board of the random generator (``delivery_env/RandomDelivery-v0``).

    Args:
        board_seed: seed of :func:`delivery_env.generator.generate_random_board` (same seed, same board
            and reward weights).
        slip: slip probability (see :class:`DeliveryEnv`).
        render_mode: see :class:`DeliveryEnv`.
        shape: ``(H, W)`` to fix the board size (up to e.g. ``(100, 100)``), else drawn as the reference.
        p_house: fraction of houses (generator extension, default 0).
        p_mud: probability that a cell is mud (generator extension, default 0).
        observation: observation mode (see :class:`DeliveryEnv`).
        view_size: ``k`` of ``observation="local_image"``.

    Returns:
        The environment; ``env.random_board`` holds the :class:`~delivery_env.generator.RandomBoard`.

    Raises:
        TypeError: for an unknown argument; ``seed=`` in particular, since the board is chosen by
            ``board_seed`` and episodes are seeded by ``env.reset(seed=...)``.
    """
    from delivery_env.generator import generate_random_board

    if "seed" in unexpected:
        raise TypeError(
            "RandomDelivery-v0 takes no 'seed' argument: the board is chosen by board_seed=<int>, and "
            "episodes are seeded by env.reset(seed=...)"
        )
    if unexpected:
        raise TypeError(
            f"RandomDelivery-v0: unexpected argument(s) {sorted(unexpected)}; expected board_seed, shape, "
            "p_house, p_mud, slip, render_mode, observation, view_size"
        )
    if isinstance(board_seed, bool) or not isinstance(board_seed, (int, np.integer)):
        raise ValueError(f"board_seed: expected an integer, got {board_seed!r}")
    random_board = generate_random_board(int(board_seed), shape=shape, p_house=p_house, p_mud=p_mud)
    env = DeliveryEnv(
        random_board.board,
        random_board.reward_weights,
        slip=slip,
        render_mode=render_mode,
        observation=observation,
        view_size=view_size,
    )
    env.random_board = random_board  # type: ignore[attr-defined]
    return env


make_random_delivery_env.metadata = DeliveryEnv.metadata  # type: ignore[attr-defined]
