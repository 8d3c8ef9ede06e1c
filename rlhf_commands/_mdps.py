"""MDP sources for the experiment commands, as JSON-able specs that cells can carry.

A *spec* names one MDP so that a cell (see :mod:`rlhf.experiments.runner`) can rebuild it in any
worker process:

* ``{"source": "generator", "seed": 7, "name": "random_7"}`` — :func:`delivery_env.generator.generate_random_board`;
* ``{"source": "file", "path": "/abs/MDP_100.json", "name": "MDP_100"}`` — a reference MDP file
  (board codes + reward weights, :func:`delivery_env.generator.load_reference_mdp`);
* ``{"source": "delivery", "name": "delivery_task"}`` — the thesis' 10 × 10 delivery task.

:class:`DeliveryDomain` (:data:`DELIVERY`) builds them for :mod:`rlhf.experiments`, which caches
the MDPs, their evaluators and policy sets per process.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym

from delivery_env import DeliveryMDP, compile_board, delivery_task
from rlhf.datasets import PreferenceDataset
from rlhf.experiments.domain import build_mdp

SHARED_DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
"""``../shared/data`` beside the repository (reference MDPs, human data)."""

REFERENCE_MDPS = SHARED_DATA / "reference_mdps"
HUMAN_DATA = SHARED_DATA / "human"


def generator_specs(n_mdps: int, seed: int) -> list[dict[str, Any]]:
    """Specs of ``n_mdps`` generated boards with seeds ``seed, seed + 1, …``."""
    if n_mdps < 1:
        raise ValueError(f"--n-mdps: expected at least 1 MDP, got {n_mdps}")
    if seed < 0:
        raise ValueError(f"--seed: expected a non-negative integer, got {seed}")
    return [{"source": "generator", "seed": seed + i, "name": f"random_{seed + i}"} for i in range(n_mdps)]


def folder_specs(folder: str | Path, limit: int | None = None) -> list[dict[str, Any]]:
    """Specs of the ``*.json`` MDP files in ``folder`` (sorted by name; the first ``limit``)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"--mdps: {folder} is not a folder of MDP JSON files")
    files = sorted(folder.glob("*.json"))
    if not files:
        raise ValueError(f"--mdps: {folder} contains no *.json MDP files")
    if limit is not None:
        files = files[:limit]
    return [{"source": "file", "path": str(p.resolve()), "name": p.stem} for p in files]


def delivery_spec() -> dict[str, Any]:
    return {"source": "delivery", "name": "delivery_task"}


@dataclass(frozen=True)
class DeliveryDomain:
    """The delivery domain for :mod:`rlhf.experiments`: MDPs, environments and human data of specs.

    Meets :class:`rlhf.experiments.domain.EnvironmentDomain` and
    :class:`rlhf.experiments.human_partitions.HumanDataDomain`; picklable (cells run in workers).
    """

    def mdp(self, spec: Mapping[str, Any]) -> DeliveryMDP:
        """The compiled MDP of a spec (``ValueError`` for an unknown source)."""
        from delivery_env.generator import generate_random_board, load_reference_mdp

        source = spec.get("source")
        if source == "generator":
            return generate_random_board(int(spec["seed"])).compile()
        if source == "file":
            return load_reference_mdp(spec["path"]).compile()
        if source == "delivery":
            return compile_board(delivery_task())
        raise ValueError(
            f"MDP spec {dict(spec)!r}: unknown source {source!r}; expected generator, file or delivery"
        )

    def env(self, spec: Mapping[str, Any], max_episode_steps: int) -> gym.Env[Any, Any]:
        """A :class:`delivery_env.DeliveryEnv` of the spec's board and reward, episodes capped."""
        from gymnasium.wrappers import TimeLimit

        from delivery_env.env import DeliveryEnv

        mdp = build_mdp(self, spec)
        assert isinstance(mdp, DeliveryMDP)
        return TimeLimit(DeliveryEnv(board=mdp.board, reward_weights=mdp.reward_weights), max_episode_steps)

    def human_mdp_spec(self) -> dict[str, Any]:
        """The published human data were collected on the thesis' delivery task."""
        return delivery_spec()

    def human_dataset(self, folder: str, condition: str) -> PreferenceDataset:
        """All pairs of one condition of the published human format in ``folder``."""
        from delivery_env.human import load_human_condition

        mdp = build_mdp(self, delivery_spec())
        assert isinstance(mdp, DeliveryMDP)
        return load_human_condition(folder, condition, mdp)


DELIVERY = DeliveryDomain()
"""The domain the experiment commands run on."""
