"""DeliveryEnv's observation modes, board files, and RandomDelivery's arguments (issues 10 and 13)."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from delivery_env import Board, BoardError, DeliveryEnv, Tile, delivery_task, make_random_delivery_env
from delivery_env.env import N_TILE_CHANNELS, OBSERVATION_MODES

IDS = ["delivery_env/Delivery-v0", "delivery_env/RandomDelivery-v0"]
IMAGE_CHANNELS = N_TILE_CHANNELS + 1


@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.parametrize("observation", OBSERVATION_MODES)
def test_every_mode_passes_both_checkers_without_warnings(env_id: str, observation: str) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = gym.make(env_id, observation=observation)
        check_env(env.unwrapped, skip_render_check=True)  # render modes: tests/delivery_env/test_env.py
        sb3_check_env(env.unwrapped, warn=True)
        sb3_check_env(env, warn=True)
        env.close()


@pytest.mark.parametrize("observation", OBSERVATION_MODES)
def test_state_observations_are_what_reset_and_step_return(observation: str) -> None:
    env = DeliveryEnv(observation=observation, slip=0.2)
    table = env.state_observations()
    assert table.shape == (100, *env.observation_space.shape)
    assert all(env.observation_space.contains(o) for o in table[:5])
    rng = np.random.default_rng(0)
    obs, info = env.reset(seed=1)
    for _ in range(60):
        np.testing.assert_array_equal(obs, table[info["state"]])
        obs, _, terminated, _, info = env.step(int(rng.integers(4)))
        if terminated:
            obs, info = env.reset()
    np.testing.assert_array_equal(env.state_observations(np.array([7, 3])), table[[7, 3]])


def test_coordinates_are_normalised_row_and_col() -> None:
    env = DeliveryEnv(observation="coordinates")
    table = env.state_observations()
    assert table.dtype == np.float32
    np.testing.assert_allclose(table[0], [0, 0])
    np.testing.assert_allclose(table[99], [1, 1])
    np.testing.assert_allclose(table[5], [0, 5 / 9], rtol=1e-6)
    np.testing.assert_allclose(table[23], [2 / 9, 3 / 9], rtol=1e-6)
    one_row = DeliveryEnv(Board.from_strings(["..G"]), observation="coordinates")
    np.testing.assert_allclose(one_row.state_observations(), [[0, 0], [0, 0.5], [0, 1]])


def test_local_image_shows_the_tiles_around_the_agent() -> None:
    env = DeliveryEnv(observation="local_image", view_size=3)
    assert env.observation_image_shape == (IMAGE_CHANNELS, 3, 3)
    images = env.state_observations().reshape(100, IMAGE_CHANNELS, 3, 3)
    assert np.all(images.sum(axis=1) == 1)  # one channel per cell
    off = N_TILE_CHANNELS
    corner = images[0]  # (row 0, col 0): the row above and the column left are off the board
    np.testing.assert_array_equal(corner[off], [[1, 1, 1], [1, 0, 0], [1, 0, 0]])
    assert corner[Tile.BLANK, 1, 1] == 1
    # (row 0, col 1): its right neighbour (0, 2) is a road block.
    assert images[1][Tile.ROADBLOCK, 1, 2] == 1
    # (row 7, col 8): the cell left of it is the mud+coin (7, 7), below it mud (8, 8).
    view = images[7 * 10 + 8]
    assert view[Tile.MUD_COIN, 1, 0] == 1 and view[Tile.MUD, 2, 1] == 1
    wide = DeliveryEnv(observation="local_image", view_size=5)
    assert wide.observation_space.shape == (IMAGE_CHANNELS * 25,)


def test_board_image_is_the_board_plus_the_agent() -> None:
    board = delivery_task()
    env = DeliveryEnv(board, observation="board_image")
    assert env.observation_image_shape == (IMAGE_CHANNELS, 10, 10)
    images = env.state_observations(np.array([0, 57])).reshape(2, IMAGE_CHANNELS, 10, 10)
    for img, (r, c) in zip(images, [(0, 0), (5, 7)]):
        np.testing.assert_array_equal(np.argmax(img[:N_TILE_CHANNELS], axis=0), board.tiles)
        agent = np.zeros((10, 10))
        agent[r, c] = 1
        np.testing.assert_array_equal(img[N_TILE_CHANNELS], agent)


def test_observation_arguments_are_checked() -> None:
    with pytest.raises(ValueError, match="observation: expected one of"):
        DeliveryEnv(observation="pixels")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="view_size: expected an odd integer"):
        DeliveryEnv(observation="local_image", view_size=4)
    with pytest.raises(ValueError, match="view_size: expected an odd integer >= 1"):
        DeliveryEnv(observation="local_image", view_size=0)
    env = DeliveryEnv(observation="coordinates")
    with pytest.raises(ValueError, match=r"states: indices must lie in 0..99"):
        env.state_observations(np.array([100]))
    with pytest.raises(ValueError, match="states: expected a 1-D array"):
        env.state_observations(np.array([[1]]))


@pytest.mark.parametrize("suffix", [".json", ".txt"])
def test_board_may_be_a_file_path(tmp_path, suffix: str) -> None:
    board = Board.from_strings(["..~G", ".H.S"])
    path = tmp_path / f"b{suffix}"
    board.save(path)
    for arg in (path, str(path)):
        env = gym.make("delivery_env/Delivery-v0", board=arg).unwrapped
        assert env.board == board
    with pytest.raises(BoardError, match=r"missing\.json: cannot read board file"):
        DeliveryEnv(str(tmp_path / "missing.json"))
    with pytest.raises(TypeError, match=r"board: expected a delivery_env\.Board or a path"):
        DeliveryEnv(3)  # type: ignore[arg-type]


def test_random_delivery_refuses_seed_with_the_reason() -> None:
    with pytest.raises(TypeError, match=r"no 'seed' argument.*board_seed=.*reset\(seed=\.\.\.\)"):
        gym.make("delivery_env/RandomDelivery-v0", seed=3)
    with pytest.raises(TypeError, match=r"unexpected argument\(s\) \['sise'\]"):
        make_random_delivery_env(1, sise=(3, 3))


def test_random_delivery_100_by_100_with_coordinates() -> None:
    env = gym.make(
        "delivery_env/RandomDelivery-v0", board_seed=2, shape=(100, 100), observation="coordinates"
    )
    u = env.unwrapped
    assert u.board.shape == (100, 100) and u.transition_sparse.shape == (40_000, 10_000)
    obs, info = env.reset(seed=0)
    r, c = info["cell"]
    np.testing.assert_allclose(obs, [r / 99, c / 99], rtol=1e-6)
    obs, *_ = env.step(1)
    assert env.observation_space.contains(obs)
