"""Tabular policies with Stable-Baselines3's ``predict`` contract (thesis §5, §7).

Every policy here meets SB3's ``PolicyPredictor`` protocol,
``predict(observation, state=None, episode_start=None, deterministic=False) -> (actions, state)``,
so ``stable_baselines3.common.evaluation.evaluate_policy`` runs on them, and it exposes the full
``(S, A)`` table of action probabilities (:attr:`TabularPolicy.probabilities`) for exact policy
evaluation (:class:`rlhf.evaluation.PolicyEvaluator`).

* :class:`TabularPolicy` — any ``(S, A)`` table of action probabilities;
* :class:`GreedyAdvantagePolicy` — greedy Â* (thesis §7): uniform over the actions within a tie
  tolerance of ``max_a Â*(s, a)`` (:func:`rlhf.planning.greedy_policy`); no RL and no environment
  samples needed;
* :meth:`TabularPolicy.from_reward` — the policy a learned reward ``r̂`` induces: value iteration on
  ``r̂``, then the maximum-entropy optimal policy (uniform over near-optimal actions, thesis §5).

Observations accepted by ``predict`` (what SB3's vector envs and users pass for a ``Discrete`` space):

=====================================  =================================  ======================
observation                            meaning                            ``actions`` shape
=====================================  =================================  ======================
``int`` / 0-d array                    one state index                    ``()``
integer array ``(n,)``                 a batch of state indices           ``(n,)``
array ``(n, 1)``                       a batch of state indices           ``(n,)``
float array ``(S,)``, one-hot          one one-hot state                  ``()``
array ``(n, S)``, one-hot rows         a batch of one-hot states          ``(n,)``
=====================================  =================================  ======================

A float ``(n,)`` array whose entries are whole numbers and which is not a single one-hot vector is
a batch of indices. The ``state`` (recurrent hidden state) is returned unchanged (``None``).

Both save to and load from a folder (``config.json`` + ``arrays.npz``, :mod:`rlhf.persistence`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rlhf.arrays import Transition, readonly
from rlhf.persistence import atomic_folder, read_arrays, read_config, write_folder
from rlhf.planning import (
    DEFAULT_GAMMA,
    GREEDY_TIE_TOL,
    greedy_policy,
    max_entropy_optimal_policy,
    value_iteration,
)
from rlhf.types import MDPArrays, TabularMDP, as_tabular_mdp

__all__ = [
    "GreedyAdvantagePolicy",
    "TabularPolicy",
    "check_table",
    "observation_to_states",
    "policy_from_reward",
]


POLICY_FORMAT_VERSION = 1


def _is_one_hot_rows(x: NDArray[Any]) -> bool:
    return bool(np.all((x == 0) | (x == 1)) and np.all(x.sum(axis=-1) == 1))


def observation_to_states(observation: Any, n_states: int) -> tuple[NDArray[np.int64], bool]:
    """Convert an observation (see the module table) into state indices.

    Args:
        observation: an ``int``, a 0-d array, ``(n,)`` or ``(n, 1)`` indices, or ``(S,)`` / ``(n, S)``
            one-hot rows.
        n_states: the number of states ``S``.

    Returns:
        ``(states (n,) int64, vectorized)``; ``vectorized`` is False for a single observation (the
        caller then returns a 0-d action array, as SB3 does).

    Raises:
        ValueError: for any other shape, non-integer indices, or indices outside ``[0, S)``.
    """
    obs = np.asarray(observation)
    vectorized = True
    if obs.ndim == 0:
        states, vectorized = obs.reshape(1), False
    elif obs.ndim == 1:
        one_hot_dtype = obs.dtype == np.bool_ or np.issubdtype(obs.dtype, np.floating)
        if obs.shape[0] == n_states and one_hot_dtype and _is_one_hot_rows(obs):
            states, vectorized = np.argmax(obs).reshape(1), False
        else:
            states = obs
    elif obs.ndim == 2 and obs.shape[1] == n_states and _is_one_hot_rows(obs):
        states = np.argmax(obs, axis=1)
    elif obs.ndim == 2 and obs.shape[1] == 1:
        states = obs[:, 0]
    elif obs.ndim == 2 and obs.shape[1] == n_states:
        raise ValueError(f"observation: rows of an ({obs.shape[0]}, {n_states}) observation must be one-hot")
    else:
        raise ValueError(
            f"observation: expected a state index, (n,) or (n, 1) indices, or one-hot rows of length "
            f"{n_states}; got shape {obs.shape}"
        )
    if states.dtype == np.bool_ or not np.issubdtype(states.dtype, np.number):
        raise ValueError(f"observation: expected numeric state indices, got dtype {obs.dtype}")
    if not np.issubdtype(states.dtype, np.integer):
        if not np.all(np.isfinite(states)) or not np.all(states == np.round(states)):
            raise ValueError(f"observation: state indices must be whole numbers, got {states[:5]}")
    states = states.astype(np.int64)
    if states.size and (states.min() < 0 or states.max() >= n_states):
        bad = states[(states < 0) | (states >= n_states)][0]
        raise ValueError(f"observation: state index {bad} outside [0, {n_states})")
    return states, vectorized


class TabularPolicy:
    """A stochastic policy given by a table of action probabilities.

    Args:
        probabilities: ``(S, A)`` action probabilities; rows sum to 1.
        seed: seed or ``np.random.Generator`` for sampling actions in :meth:`predict`.

    Raises:
        ValueError: if ``probabilities`` is not an ``(S, A)`` table of probabilities.
    """

    def __init__(
        self, probabilities: NDArray[np.float64], seed: int | np.random.Generator | None = None
    ) -> None:
        pi = np.array(probabilities, dtype=np.float64)
        if pi.ndim != 2 or pi.shape[0] == 0 or pi.shape[1] == 0:
            raise ValueError(f"probabilities: expected a non-empty (S, A) table, got shape {pi.shape}")
        if not np.all(np.isfinite(pi)) or (pi < 0).any():
            raise ValueError("probabilities: expected finite, non-negative action probabilities")
        sums = pi.sum(axis=1)
        bad = np.flatnonzero(np.abs(sums - 1.0) > 1e-8)
        if bad.size:
            raise ValueError(f"probabilities: row of state {bad[0]} sums to {sums[bad[0]]:.6g}, expected 1")
        self._probabilities = readonly(pi)
        self._cumulative = np.cumsum(pi, axis=1)
        self._cumulative[:, -1] = 1.0
        self.rng = np.random.default_rng(seed)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_reward(
        cls,
        transition_matrix: Transition,
        reward_matrix: NDArray[np.float64],
        terminal_mask: NDArray[np.bool_] | None = None,
        gamma: float = DEFAULT_GAMMA,
        tol: float = GREEDY_TIE_TOL,
        seed: int | np.random.Generator | None = None,
    ) -> TabularPolicy:
        """The maximum-entropy optimal policy of a (learned) reward (thesis §5).

        Value iteration on ``reward_matrix`` gives ``Q*_r̂``; the policy is uniform over the actions
        within ``tol`` of ``max_a Q*_r̂(s, a)``.

        Args:
            transition_matrix: ``(S, A, S)`` dense or ``(S·A, S)`` sparse dynamics.
            reward_matrix: ``(S, A)`` learned reward ``r̂(s, a)`` (expected over ``s'``), or ``Â*`` used
                as a reward (thesis §7, "greedy Q*_{r=Â*}").
            terminal_mask: ``(S,)`` absorbing states.
            gamma: planning discount.
            tol: tie tolerance of the maximum-entropy policy.
            seed: sampling seed for :meth:`predict`.
        """
        res = value_iteration(transition_matrix, reward_matrix, terminal_mask, gamma)
        return cls(max_entropy_optimal_policy(res.q_values, tol), seed=seed)

    @classmethod
    def from_q_values(
        cls,
        q_values: NDArray[np.float64],
        tol: float = GREEDY_TIE_TOL,
        seed: int | np.random.Generator | None = None,
    ) -> TabularPolicy:
        """Greedy in a ``(S, A)`` table of Q-values: uniform over the actions within ``tol`` of the max."""
        return cls(greedy_policy(check_table("q_values", q_values), tol), seed=seed)

    # ------------------------------------------------------------------ properties
    @property
    def probabilities(self) -> NDArray[np.float64]:
        """``(S, A)`` read-only action probabilities (what exact policy evaluation takes)."""
        return self._probabilities

    @property
    def n_states(self) -> int:
        return int(self._probabilities.shape[0])

    @property
    def n_actions(self) -> int:
        return int(self._probabilities.shape[1])

    def deterministic_actions(self) -> NDArray[np.int64]:
        """``(S,)``: the action :meth:`predict` returns with ``deterministic=True`` in each state (the most
        probable one, first index on ties)."""
        actions: NDArray[np.int64] = np.argmax(self._probabilities, axis=1)
        return actions

    # ------------------------------------------------------------------ SB3 contract
    def predict(
        self,
        observation: Any,
        state: tuple[NDArray[Any], ...] | None = None,
        episode_start: NDArray[Any] | None = None,
        deterministic: bool = False,
    ) -> tuple[NDArray[np.int64], tuple[NDArray[Any], ...] | None]:
        """Actions for observations, SB3-style.

        Args:
            observation: state index/indices or one-hot rows (see the module docstring).
            state: recurrent state; unused and returned as is.
            episode_start: unused (no recurrent state).
            deterministic: take :meth:`deterministic_actions` instead of sampling from the probabilities.

        Returns:
            ``(actions, state)``: ``actions`` is a 0-d int64 array for a single observation, ``(n,)``
            for a batch.
        """
        del episode_start
        states, vectorized = observation_to_states(observation, self.n_states)
        if deterministic:
            actions = self.deterministic_actions()[states]
        else:
            # The first action whose cumulative probability exceeds u ∈ [0, 1): never one of
            # probability 0, even for u = 0.
            u = np.asarray(self.rng.random(states.shape[0]))
            actions = (self._cumulative[states] <= u[:, None]).sum(axis=1)
            actions = np.minimum(actions, self.n_actions - 1)
        actions = actions.astype(np.int64)
        if not vectorized:
            actions = actions.reshape(())
        return actions, state

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n_states={self.n_states}, n_actions={self.n_actions})"

    # ------------------------------------------------------------------ persistence
    def _saved(self) -> tuple[dict[str, Any], dict[str, NDArray[np.float64]]]:
        return {}, {"probabilities": self._probabilities}

    def save(self, path: str | Path) -> None:
        """Write the folder ``path`` (``config.json`` + ``arrays.npz``); the sampling generator is not saved."""
        extra, arrays = self._saved()
        config = {
            "class": type(self).__name__,
            "format_version": POLICY_FORMAT_VERSION,
            "n_states": self.n_states,
            "n_actions": self.n_actions,
            **extra,
        }
        with atomic_folder(path) as folder:
            write_folder(folder, config, arrays)

    @classmethod
    def load(cls, path: str | Path, seed: int | np.random.Generator | None = None) -> TabularPolicy:
        """Read a folder written by :meth:`save` (``TabularPolicy.load`` also reads a saved
        :class:`GreedyAdvantagePolicy`).

        Raises:
            ValueError: a missing, corrupt or inconsistent file, or a policy of another class.
        """
        kinds = [c.__name__ for c in (cls, *_subclasses(cls))]
        config = read_config(path, kinds, POLICY_FORMAT_VERSION)
        target = next(c for c in (cls, *_subclasses(cls)) if c.__name__ == config["class"])
        shape = (config.get("n_states"), config.get("n_actions"))
        try:
            return target._from_saved(path, config, shape, seed)
        except ValueError as e:
            if str(e).startswith(str(path)):
                raise
            raise ValueError(f"{path}: {e}") from None

    @classmethod
    def _from_saved(
        cls,
        path: str | Path,
        config: dict[str, Any],
        shape: tuple[Any, Any],
        seed: int | np.random.Generator | None,
    ) -> TabularPolicy:
        pi = read_arrays(path, ["probabilities"])["probabilities"]
        if pi.shape != shape:
            raise ValueError(f"{path}: probabilities of shape {pi.shape}, the config says {shape}")
        return cls(pi, seed=seed)


def _subclasses(cls: type[TabularPolicy]) -> list[type[TabularPolicy]]:
    out: list[type[TabularPolicy]] = []
    for sub in cls.__subclasses__():
        out += [sub, *_subclasses(sub)]
    return out


class GreedyAdvantagePolicy(TabularPolicy):
    """Greedy Â* (thesis §7): greedy with respect to a learned optimal advantage.

    The probabilities are :func:`rlhf.planning.greedy_policy` of ``Â*``: uniform over the actions
    within ``tol`` of ``max_a Â*(s, a)``; ``deterministic=True`` takes ``argmax_a Â*`` (first index on
    exact ties). No environment samples are used.

    Args:
        advantage: ``(S, A)`` learned ``Â*``.
        tol: tie tolerance.
        seed: sampling seed.
    """

    def __init__(
        self,
        advantage: NDArray[np.float64],
        tol: float = GREEDY_TIE_TOL,
        seed: int | np.random.Generator | None = None,
    ) -> None:
        adv = check_table("advantage", advantage)
        if not tol >= 0:
            raise ValueError(f"tol: expected a non-negative tie tolerance, got {tol}")
        super().__init__(greedy_policy(adv, tol), seed=seed)
        self._advantage = readonly(adv)
        self.tol = float(tol)

    @property
    def advantage(self) -> NDArray[np.float64]:
        """``(S, A)`` the advantage table the policy is greedy on (read-only)."""
        return self._advantage

    def deterministic_actions(self) -> NDArray[np.int64]:
        actions: NDArray[np.int64] = np.argmax(self._advantage, axis=1)
        return actions

    def _saved(self) -> tuple[dict[str, Any], dict[str, NDArray[np.float64]]]:
        return {"tol": self.tol}, {"advantage": self._advantage}

    @classmethod
    def _from_saved(
        cls,
        path: str | Path,
        config: dict[str, Any],
        shape: tuple[Any, Any],
        seed: int | np.random.Generator | None,
    ) -> TabularPolicy:
        adv = read_arrays(path, ["advantage"])["advantage"]
        if adv.shape != shape:
            raise ValueError(f"{path}: advantage of shape {adv.shape}, the config says {shape}")
        tol = config.get("tol")
        if not isinstance(tol, (int, float)) or isinstance(tol, bool):
            raise ValueError(f"{path}: config tol {tol!r} is not a number")
        return cls(adv, float(tol), seed=seed)


def policy_from_reward(
    mdp: TabularMDP | MDPArrays,
    reward_matrix: NDArray[np.float64],
    gamma: float = DEFAULT_GAMMA,
    tol: float = GREEDY_TIE_TOL,
    seed: int | np.random.Generator | None = None,
) -> TabularPolicy:
    """:meth:`TabularPolicy.from_reward` on the dynamics of any :class:`rlhf.types.TabularMDP`.

    Args:
        mdp: the dynamics.
        reward_matrix: ``(S, A)`` learned reward.
        gamma: planning discount.
        tol: tie tolerance.
        seed: sampling seed.
    """
    arrays = as_tabular_mdp(mdp)
    return TabularPolicy.from_reward(arrays.transition, reward_matrix, arrays.terminal_mask, gamma, tol, seed)


def check_table(name: str, table: NDArray[Any]) -> NDArray[np.float64]:
    """``table`` as a new finite, non-empty ``(S, A)`` float64 array (a copy: the caller may freeze it).

    Raises:
        ValueError: naming ``name``, if ``table`` is not 2-d and non-empty, or holds NaN/inf.
    """
    arr = np.array(table, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"{name}: expected a non-empty (S, A) table, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or infinite values")
    return arr
