"""What an experiment needs from a domain, and the per-process caches of what it builds.

An experiment's cells are JSON-able dicts (:mod:`rlhf.experiments.runner`); the MDP of a cell is
named by a JSON-able *spec* (e.g. ``{"source": "generator", "seed": 7, "name": "random_7"}``) that
only the domain understands. The experiment functions take a *domain*: a picklable object (a
top-level class's instance, so cells can run in worker processes or Ray tasks) that turns a spec into
an MDP (:class:`ExperimentDomain`), and for the Q-learning experiment into a Gymnasium environment
(:class:`EnvironmentDomain`). ``rlhf`` never imports a concrete domain; the command layer passes one
(``delivery_env``'s boards).

Built MDPs, their :class:`~rlhf.evaluation.PolicyEvaluator` and their regret policy sets Π are cached
per process (cells of one worker often share an MDP), keyed by the domain and the spec.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np

from rlhf.arrays import Transition
from rlhf.evaluation import PolicyEvaluator
from rlhf.experiments.seeds import stable_seed
from rlhf.successor_features import PolicySet, generate_policy_set
from rlhf.types import ExpectedFeatures, RewardMDP, SparseTransitions, as_tabular_mdp

__all__ = [
    "DENSE_POLICY_SET_MAX_STATES",
    "EnvironmentDomain",
    "ExperimentDomain",
    "build_mdp",
    "evaluator_for",
    "freeze_spec",
    "policy_set_for",
]

DENSE_POLICY_SET_MAX_STATES = 1500
"""Up to this many states Π is planned on the dense transitions (much faster), above on the sparse ones."""


@runtime_checkable
class ExperimentDomain(Protocol):
    """Builds the MDP a JSON-able spec names (the MDP knows its true reward weights).

    Hashable (the per-process caches are keyed by it), e.g. a frozen dataclass.
    """

    def __hash__(self) -> int: ...

    def mdp(self, spec: Mapping[str, Any]) -> RewardMDP:
        """The MDP of ``spec``; ``ValueError`` for a spec this domain does not know."""
        ...


@runtime_checkable
class EnvironmentDomain(ExperimentDomain, Protocol):
    """A domain that also gives the Gymnasium environment of a spec's MDP (same dynamics and reward)."""

    def env(self, spec: Mapping[str, Any], max_episode_steps: int) -> gym.Env[Any, Any]:
        """A fresh environment of ``spec``'s MDP, episodes capped at ``max_episode_steps`` steps."""
        ...


def freeze_spec(spec: Mapping[str, Any]) -> str:
    """The canonical JSON of a spec (the cache key)."""
    return json.dumps(dict(spec), sort_keys=True)


@functools.lru_cache(maxsize=64)
def _build(domain: ExperimentDomain, frozen: str) -> RewardMDP:
    return domain.mdp(json.loads(frozen))


def build_mdp(domain: ExperimentDomain, spec: Mapping[str, Any]) -> RewardMDP:
    """``domain.mdp(spec)``, cached per process."""
    return _build(domain, freeze_spec(spec))


@functools.lru_cache(maxsize=64)
def _evaluator(domain: ExperimentDomain, frozen: str, gamma: float) -> PolicyEvaluator:
    return PolicyEvaluator.from_mdp(_build(domain, frozen), gamma=gamma)


def evaluator_for(domain: ExperimentDomain, spec: Mapping[str, Any], gamma: float) -> PolicyEvaluator:
    """The true-reward :class:`PolicyEvaluator` of a spec's MDP (cached per process)."""
    return _evaluator(domain, freeze_spec(spec), float(gamma))


@functools.lru_cache(maxsize=64)
def _policy_set(domain: ExperimentDomain, frozen: str, gamma: float, n_policies: int) -> PolicySet:
    mdp = _build(domain, frozen)
    features = (
        mdp.expected_features if isinstance(mdp, ExpectedFeatures) else as_tabular_mdp(mdp).expected_features
    )
    n_states = int(np.asarray(mdp.terminal_mask).shape[0])
    rng = np.random.default_rng(stable_seed("policy_set", json.loads(frozen), gamma, n_policies))
    # Dense transitions for small boards, as the learners use (much faster planning), CSR otherwise.
    transition: Transition
    if n_states > DENSE_POLICY_SET_MAX_STATES and isinstance(mdp, SparseTransitions):
        transition = mdp.transition_sparse
    else:
        transition = mdp.transition_matrix
    return generate_policy_set(
        transition,
        features,
        mdp.terminal_mask,
        mdp.reward_weights,
        rng,
        n_policies=n_policies,
        gamma=gamma,
    )


def policy_set_for(
    domain: ExperimentDomain, spec: Mapping[str, Any], gamma: float = 0.999, n_policies: int = 100
) -> PolicySet:
    """The regret model's policy set Π of a spec's MDP (REFERENCE A4: random reward weights, the true
    optimal policy excluded), seeded by the spec, so every cell on one MDP uses the same Π (cached)."""
    return _policy_set(domain, freeze_spec(spec), float(gamma), int(n_policies))
