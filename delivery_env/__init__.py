"""The delivery domain of the regret-model thesis as Gymnasium environments.

``gym.make("delivery_env/Delivery-v0")`` is the thesis' 10 × 10 delivery task;
``gym.make("delivery_env/RandomDelivery-v0", board_seed=3)`` is a board from the paper's generator
(``shape=(100, 100)`` fixes its size). ``observation="coordinates" | "local_image" | "board_image"``
gives either env non-tabular observations (``info["state"]`` keeps the tabular state).
"""

import gymnasium as gym

from delivery_env.board import (
    DELIVERY_REWARD_WEIGHTS,
    FEATURE_NAMES,
    Board,
    BoardError,
    Tile,
    delivery_task,
)
from delivery_env.env import (
    OBSERVATION_MODES,
    DeliveryEnv,
    ObservationMode,
    RenderDependencyError,
    make_random_delivery_env,
)
from delivery_env.generator import RandomBoard, generate_random_board, is_valid_board, load_reference_mdp
from delivery_env.mdp import ACTION_NAMES, DeliveryMDP, compile_board
from delivery_env.rendering import render_board, render_text, write_png

__all__ = [
    "ACTION_NAMES",
    "DELIVERY_REWARD_WEIGHTS",
    "FEATURE_NAMES",
    "OBSERVATION_MODES",
    "Board",
    "BoardError",
    "DeliveryEnv",
    "DeliveryMDP",
    "ObservationMode",
    "RandomBoard",
    "RenderDependencyError",
    "Tile",
    "compile_board",
    "delivery_task",
    "generate_random_board",
    "is_valid_board",
    "load_reference_mdp",
    "make_random_delivery_env",
    "render_board",
    "render_text",
    "write_png",
]

MAX_EPISODE_STEPS = 1000

if "delivery_env/Delivery-v0" not in gym.registry:
    gym.register(
        id="delivery_env/Delivery-v0",
        entry_point="delivery_env.env:DeliveryEnv",
        max_episode_steps=MAX_EPISODE_STEPS,
    )
    gym.register(
        id="delivery_env/RandomDelivery-v0",
        entry_point="delivery_env.env:make_random_delivery_env",
        max_episode_steps=MAX_EPISODE_STEPS,
    )
