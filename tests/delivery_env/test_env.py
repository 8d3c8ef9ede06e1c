"""The Gymnasium environment: checkers, seeding, dynamics through step(), errors, rendering."""

from __future__ import annotations

import importlib.util
import os
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import delivery_env
from delivery_env import Board, DeliveryEnv, Tile, compile_board, delivery_task, make_random_delivery_env
from delivery_env.rendering import (
    AGENT,
    encode_png,
    render_board,
    render_text,
    tile_images,
    write_png,
)
from rlhf.planning import value_iteration

# The "human" render mode opens a pygame window: without a display, SDL's dummy driver.
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
HAVE_PYGAME = importlib.util.find_spec("pygame") is not None

IDS = ["delivery_env/Delivery-v0", "delivery_env/RandomDelivery-v0"]
UP, DOWN, LEFT, RIGHT = range(4)


@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.parametrize("render_mode", [None, "ansi", "rgb_array"])
def test_gymnasium_and_sb3_checkers_pass_without_warnings(env_id: str, render_mode: str | None) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = gym.make(env_id, render_mode=render_mode)
        # check_env also makes the env in every declared render mode, "human" (pygame) included.
        check_env(env.unwrapped, skip_render_check=not HAVE_PYGAME)
        sb3_check_env(env.unwrapped, warn=True)
        sb3_check_env(env, warn=True)
        env.close()


def test_registration_and_defaults() -> None:
    env = gym.make("delivery_env/Delivery-v0")
    assert env.spec is not None and env.spec.max_episode_steps == delivery_env.MAX_EPISODE_STEPS == 1000
    u = env.unwrapped
    assert isinstance(u, DeliveryEnv)
    assert u.observation_space == gym.spaces.Discrete(100) and u.action_space == gym.spaces.Discrete(4)
    assert u.board == delivery_task()
    np.testing.assert_array_equal(u.reward_weights, [-1, 50, -50, 1, -1, -2])
    mdp = compile_board(delivery_task())
    for name in (
        "transition_matrix",
        "feature_matrix",
        "reward_matrix",
        "terminal_mask",
        "initial_state_dist",
    ):
        arr = getattr(u, name)
        np.testing.assert_array_equal(arr, getattr(mdp, name))
        assert not arr.flags.writeable, name
    assert u.mdp.board is u.board
    assert DeliveryEnv.metadata["render_modes"] == ["human", "ansi", "rgb_array"]
    assert "## Action Space" in (DeliveryEnv.__doc__ or "") and "## Version History" in (
        DeliveryEnv.__doc__ or ""
    )


def test_random_delivery_uses_board_seed() -> None:
    a = gym.make("delivery_env/RandomDelivery-v0", board_seed=3).unwrapped
    b = gym.make("delivery_env/RandomDelivery-v0", board_seed=3).unwrapped
    c = gym.make("delivery_env/RandomDelivery-v0", board_seed=4).unwrapped
    assert a.board == b.board and np.array_equal(a.reward_weights, b.reward_weights)
    assert a.board != c.board or not np.array_equal(a.reward_weights, c.reward_weights)
    np.testing.assert_array_equal(a.reward_weights, a.random_board.reward_weights)
    d = gym.make("delivery_env/RandomDelivery-v0", board_seed=1, shape=(4, 7), p_mud=0.5).unwrapped
    assert d.board.shape == (4, 7) and d.observation_space.n == 28
    with pytest.raises(ValueError, match="board_seed: expected an integer"):
        make_random_delivery_env(board_seed="x")  # type: ignore[arg-type]


def test_any_board_and_weights_can_be_passed() -> None:
    board = Board.from_strings(["..~", "SHG"])
    env = gym.make("delivery_env/Delivery-v0", board=board, reward_weights=np.arange(6.0), slip=0.1)
    u = env.unwrapped
    assert u.board is board and u.observation_space.n == 6
    np.testing.assert_array_equal(u.reward_weights, np.arange(6.0))
    assert u.mdp.slip == 0.1
    with pytest.raises(TypeError, match=r"board: expected a delivery_env\.Board"):
        DeliveryEnv(board=["..G"])  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="render_mode: expected None or one of"):
        DeliveryEnv(render_mode="video")


def test_reset_seeding_and_start_distribution() -> None:
    env = DeliveryEnv()
    starts = [env.reset(seed=s)[0] for s in range(10)]
    assert starts == [env.reset(seed=s)[0] for s in range(10)]
    env.reset(seed=123)
    seen = {env.reset()[0] for _ in range(2000)}
    support = set(np.flatnonzero(env.initial_state_dist > 0).tolist())
    assert seen == support and len(seen) == 92
    obs, info = env.reset(seed=0)
    assert isinstance(obs, int) and info["state"] == obs and info["cell"] == divmod(obs, 10)


def test_reset_start_state_option() -> None:
    env = DeliveryEnv()
    obs, info = env.reset(options={"start_state": 79})
    assert obs == 79 and info["cell"] == (7, 9)
    obs, _ = env.reset(options={"start_state": np.int64(0)})
    assert obs == 0
    with pytest.raises(ValueError, match=r"start_state'\]: state 89 \(row 8, col 9\) is a mud_goal cell"):
        env.reset(options={"start_state": 89})
    with pytest.raises(ValueError, match=r"state 34 \(row 3, col 4\) is a house cell"):
        env.reset(options={"start_state": 34})
    with pytest.raises(ValueError, match=r"expected a state index in 0..99, got 100"):
        env.reset(options={"start_state": 100})
    with pytest.raises(ValueError, match=r"expected a state index in 0..99, got 2.5"):
        env.reset(options={"start_state": 2.5})
    with pytest.raises(
        ValueError, match=r"options: unknown key\(s\) \['start'\]; expected only 'start_state'"
    ):
        env.reset(options={"start": 3})
    assert env.reset(options={})[0] in range(100)


def test_step_before_reset_and_invalid_actions() -> None:
    env = DeliveryEnv()
    with pytest.raises(RuntimeError, match=r"step\(\) called before reset\(\)"):
        env.step(0)
    env.reset(seed=0)
    for bad in (4, -1, 1.5, "up", np.array([1, 2])):
        with pytest.raises(ValueError, match=r"action: expected an integer in 0..3 .* got"):
            env.step(bad)  # type: ignore[arg-type]
    env.step(np.int64(1))
    env.step(np.array(2))


def test_step_rewards_features_and_termination() -> None:
    env = DeliveryEnv()
    env.reset(options={"start_state": 79})  # (7,9) mud, goal below
    obs, reward, terminated, truncated, info = env.step(DOWN)
    assert (obs, reward, terminated, truncated) == (89, 50.0, True, False)
    np.testing.assert_array_equal(info["features"], [0, 1, 0, 0, 0, 0])
    assert info["features"].dtype == np.float64 and info["tile"] == "mud_goal"
    # Absorbing afterwards: zero reward and features, still terminated.
    obs, reward, terminated, _, info = env.step(LEFT)
    assert (obs, reward, terminated) == (89, 0.0, True)
    np.testing.assert_array_equal(info["features"], np.zeros(6))
    # A bump on a mud cell: (6,0) right into the house costs mud (-2); no coin or road block features.
    env.reset(options={"start_state": 60})
    obs, reward, terminated, _, info = env.step(RIGHT)
    assert (obs, reward, terminated) == (60, -2.0, False)
    np.testing.assert_array_equal(info["features"], [0, 0, 0, 0, 0, 1])
    # Sheep: -50 and terminated.
    env.reset(options={"start_state": 12})
    obs, reward, terminated, _, _ = env.step(DOWN)
    assert (obs, reward, terminated) == (22, -50.0, True)


def test_greedy_rollouts_collect_v_star() -> None:
    env = DeliveryEnv()
    res = value_iteration(env.transition_matrix, env.reward_matrix, env.terminal_mask, gamma=1.0)
    greedy = np.argmax(res.q_values, axis=1)
    for start in (0, 9, 45, 90):
        obs, _ = env.reset(options={"start_state": start})
        total, terminated, steps = 0.0, False, 0
        while not terminated and steps < 100:
            obs, reward, terminated, _, info = env.step(int(greedy[obs]))
            assert reward == pytest.approx(float(info["features"] @ env.reward_weights))
            total += reward
            steps += 1
        assert terminated and total == res.values[start]


def test_slip_frequencies_follow_next_probs() -> None:
    env = DeliveryEnv(slip=0.3)
    env.reset(seed=5)
    counts: dict[int, int] = {}
    n = 6000
    for _ in range(n):
        env.reset(options={"start_state": 55})
        obs, *_ = env.step(RIGHT)
        counts[obs] = counts.get(obs, 0) + 1
    expected = env.transition_matrix[55, RIGHT]
    for s, p in enumerate(expected):
        freq = counts.get(s, 0) / n
        assert abs(freq - p) < 4 * np.sqrt(max(p * (1 - p), 1e-12) / n) + 1e-12, (s, freq, p)
    assert set(counts) == {54, 56, 45, 55}  # (6,5) below is a house: a slip down bumps


def test_same_seed_same_trajectory_with_slip() -> None:
    def rollout(seed: int) -> list[int]:
        env = DeliveryEnv(slip=0.5)
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for a in [0, 1, 2, 3] * 5:
            obs, *_ = env.step(a)
            out.append(obs)
        return out

    assert rollout(7) == rollout(7)
    assert any(rollout(7) != rollout(s) for s in range(8, 12))


# --------------------------------------------------------------------------- rendering


def test_render_ansi() -> None:
    env = DeliveryEnv(render_mode="ansi")
    env.reset(options={"start_state": 5})
    text = env.render()
    assert isinstance(text, str)
    lines = text.splitlines()
    assert lines[0] == "..R..A...." and lines[8] == "..R....~~g"
    env.step(RIGHT)
    lines = env.render().splitlines()  # type: ignore[union-attr]
    assert lines[0] == "  (Right)" and lines[1] == "..R...A..."
    assert render_text(delivery_task()) == str(delivery_task()) + "\n"


def test_render_rgb_array_shows_tiles_and_agent() -> None:
    env = DeliveryEnv(render_mode="rgb_array")
    env.reset(options={"start_state": 0})
    img = env.render()
    assert isinstance(img, np.ndarray) and img.dtype == np.uint8 and img.shape == (481, 481, 3)
    np.testing.assert_array_equal(img[24, 24], AGENT)  # agent disc at the centre of cell (0, 0)
    env.reset(options={"start_state": 79})
    img2 = env.render()
    np.testing.assert_array_equal(img2[7 * 48 + 24, 9 * 48 + 24], AGENT)
    assert not np.array_equal(img2[24, 24], AGENT)
    # Every tile kind has its own picture; mud versions differ from the plain ones.
    tiles = tile_images(48).reshape(12, -1)
    assert len({t.tobytes() for t in tiles}) == 12
    for plain, mud in [(Tile.BLANK, Tile.MUD), (Tile.COIN, Tile.MUD_COIN), (Tile.SHEEP, Tile.MUD_SHEEP)]:
        assert np.abs(tiles[plain].astype(int) - tiles[mud].astype(int)).mean() > 10


def test_render_board_path_png_and_errors(tmp_path) -> None:
    board = delivery_task()
    plain = render_board(board)
    with_path = render_board(board, agent=(0, 0), path=[0, 1, 11, (2, 1)], cell_size=32)
    assert plain.shape == (481, 481, 3) and with_path.shape == (321, 321, 3)
    assert not np.array_equal(render_board(board, path=[0, 1, 11]), plain)
    write_png(tmp_path / "board.png", plain)
    data = (tmp_path / "board.png").read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data == encode_png(plain)
    matplotlib_image = pytest.importorskip("matplotlib.image")
    back = matplotlib_image.imread(tmp_path / "board.png")
    np.testing.assert_array_equal(np.rint(back[..., :3] * 255).astype(np.uint8), plain)
    with pytest.raises(ValueError, match=r"agent: state 100 is outside 0..99"):
        render_board(board, agent=100)
    with pytest.raises(ValueError, match=r"path\[1\]: cell \(row 10, col 0\) is off the 10x10 board"):
        render_board(board, path=[(0, 0), (10, 0)])
    with pytest.raises(ValueError, match="image: expected a uint8 array"):
        encode_png(plain.astype(float))


def test_render_without_mode_warns() -> None:
    env = DeliveryEnv()
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="without specifying any render mode"):
        assert env.render() is None


@pytest.mark.skipif(not HAVE_PYGAME, reason="the [render] extra (pygame) is not installed")
def test_human_mode_opens_a_pygame_window() -> None:
    import pygame

    human = DeliveryEnv(render_mode="human")
    human.reset(seed=0)
    assert pygame.display.get_surface().get_size() == (481, 481)
    human.step(0)
    human.close()
    assert not pygame.display.get_init()


def test_human_mode_without_pygame_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pygame", None)  # `import pygame` now raises ImportError
    with pytest.raises(ImportError, match=r'render_mode="human" needs pygame.*regret-rlhf\[render\]'):
        DeliveryEnv(render_mode="human")
    with pytest.raises(gym.error.DependencyNotInstalled):
        gym.make("delivery_env/Delivery-v0", render_mode="human")
    DeliveryEnv(render_mode="ansi")  # the other modes need no pygame


def test_human_rendering_wrapper() -> None:
    pytest.importorskip("pygame")
    import os

    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    env = gym.wrappers.HumanRendering(gym.make("delivery_env/Delivery-v0", render_mode="rgb_array"))
    env.reset(seed=0)
    env.step(0)
    env.close()
