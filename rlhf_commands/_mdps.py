"""MDP sources for the experiment commands, as JSON-able specs that cells can carry.

A *spec* names one MDP so that a cell (see :mod:`rlhf.experiments.runner`) can rebuild it in any
worker process:

* ``{"source": "generator", "seed": 7, "name": "random_7"}`` — :func:`delivery_env.generator.generate_random_board`;
* ``{"source": "file", "path": "/abs/MDP_100.json", "name": "MDP_100"}`` — a reference MDP file
  (board codes + reward weights, :func:`delivery_env.generator.load_reference_mdp`);
* ``{"source": "delivery", "name": "delivery_task"}`` — the thesis' 10 × 10 delivery task.

Built MDPs and their :class:`~rlhf.evaluation.PolicyEvaluator` are cached per process (cells of one
worker often share an MDP).
"""

from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import Any, Mapping

from delivery_env import DeliveryMDP, compile_board, delivery_task
from rlhf.evaluation import PolicyEvaluator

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


def _freeze(spec: Mapping[str, Any]) -> str:
    return json.dumps(dict(spec), sort_keys=True)


@functools.lru_cache(maxsize=64)
def _build(frozen: str) -> DeliveryMDP:
    from delivery_env.generator import generate_random_board, load_reference_mdp

    spec = json.loads(frozen)
    source = spec.get("source")
    if source == "generator":
        return generate_random_board(int(spec["seed"])).compile()
    if source == "file":
        return load_reference_mdp(spec["path"]).compile()
    if source == "delivery":
        return compile_board(delivery_task())
    raise ValueError(f"MDP spec {spec!r}: unknown source {source!r}; expected generator, file or delivery")


def build_mdp(spec: Mapping[str, Any]) -> DeliveryMDP:
    """The compiled MDP of a spec (cached per process)."""
    return _build(_freeze(spec))


@functools.lru_cache(maxsize=64)
def _evaluator(frozen: str, gamma: float) -> PolicyEvaluator:
    return PolicyEvaluator.from_mdp(_build(frozen), gamma=gamma)


def evaluator_for(spec: Mapping[str, Any], gamma: float = 0.999) -> PolicyEvaluator:
    """The true-reward :class:`PolicyEvaluator` of a spec's MDP (cached per process)."""
    return _evaluator(_freeze(spec), float(gamma))


@functools.lru_cache(maxsize=64)
def _policy_set(frozen: str, gamma: float, n_policies: int) -> Any:
    import numpy as np

    from rlhf.successor_features import generate_policy_set
    from rlhf_commands._learn import stable_seed

    mdp = _build(frozen)
    rng = np.random.default_rng(stable_seed("policy_set", json.loads(frozen), gamma, n_policies))
    # Dense transitions for small boards, as the learners use (much faster planning), CSR otherwise.
    transition = mdp.transition_matrix if mdp.n_states <= 1500 else mdp.transition_sparse
    return generate_policy_set(
        transition,
        mdp.expected_features,
        mdp.terminal_mask,
        mdp.reward_weights,
        rng,
        n_policies=n_policies,
        gamma=gamma,
    )


def policy_set_for(spec: Mapping[str, Any], gamma: float = 0.999, n_policies: int = 100) -> Any:
    """The regret model's policy set Π of a spec's MDP (REFERENCE A4: random reward weights, the true
    optimal policy excluded), seeded by the spec, so every cell on one MDP uses the same Π (cached)."""
    return _policy_set(_freeze(spec), float(gamma), int(n_policies))
