"""Tabular Q-learning with a Stable-Baselines3-like API (thesis §7.3, Fig. 10; REFERENCE A5).

:class:`QLearning` is the learner behind the thesis' Q-learning curves: tabular ``Q`` initialised to 0,
step size ``α``, ε-greedy exploration with ε multiplied by a decay factor after **every** environment
step (globally, across episodes), episodes capped by the env's ``TimeLimit`` (1000 steps on
``delivery_env/Delivery-v0``). Defaults are the reference's (α 0.5, γ 0.999, ε 0.4 × 0.99 per step,
so ε < 0.004 after ~460 steps). Update (Watkins' Q-learning, Sutton & Barto Eq. 6.8)::

    Q(s, a) ← Q(s, a) + α [r + γ · (1 − terminated) · max_a' Q(s', a') − Q(s, a)]

A terminal transition does not bootstrap; a truncated one (time limit) does. Greedy actions break
ties uniformly at random with the learner's own seeded generator (the reference's IHP behaviour;
taking the first index would bias exploration towards action 0 while Q is still 0).

It looks like an SB3 algorithm where that helps: ``learn(total_timesteps, callback=...)`` returns
``self``; callbacks are SB3 :class:`~stable_baselines3.common.callbacks.BaseCallback` objects
(``_on_step`` returning ``False`` stops training; ``self.locals`` carries ``obs``, ``action``,
``reward``, ``info``, ...); ``logger`` is SB3's (stdout, CSV, TensorBoard: ``rollout/ep_rew_mean``,
``rollout/ep_len_mean``, ``rollout/exploration_rate``, ``train/td_error_mean``, ``time/fps``, ...);
``predict`` meets SB3's policy contract so ``evaluate_policy`` runs on it; ``save``/``load`` use the
folder format of :mod:`rlhf.persistence` (``config.json`` + ``arrays.npz`` with ``q_table``). Episodes
on a learned reward (:class:`rlhf.wrappers.LearnedRewardWrapper`) also log their true return,
``rollout/ep_true_rew_mean``, from ``info["original_reward"]``.

It steps one :class:`gymnasium.Env` (tabular Q-learning is sequential); a vectorised env is refused
with a ``TypeError``.
"""

from __future__ import annotations

import os
import time
from collections import deque
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.utils import configure_logger
from stable_baselines3.common.vec_env import VecEnv

from rlhf.callbacks import TqdmCallback, as_callback, folderless_logger
from rlhf.persistence import atomic_folder, read_arrays, read_config, write_folder
from rlhf.planning import GREEDY_TIE_TOL, greedy_policy
from rlhf.policies import TabularPolicy, observation_to_states

if TYPE_CHECKING:
    from stable_baselines3.common.base_class import BaseAlgorithm

__all__ = ["QLearning"]

FORMAT_VERSION = 2

_CONSTRUCTOR = (
    "learning_rate",
    "gamma",
    "exploration_initial_eps",
    "exploration_decay",
    "exploration_final_eps",
    "max_episode_steps",
    "seed",
    "log_interval",
)


class QLearning:
    """Tabular Q-learning on an env with ``Discrete`` observations and actions.

    Args:
        env: a single (non-vectorised) Gymnasium env, or its registered id (``gym.make``); may be None
            for a loaded model used only for ``predict``.
        learning_rate: step size ``α`` in ``(0, 1]``.
        gamma: discount in ``[0, 1]``.
        exploration_initial_eps: ε at the first step.
        exploration_decay: ε is multiplied by this after every step (global, across episodes).
        exploration_final_eps: lower bound on ε.
        max_episode_steps: optional extra cap on episode length (the env's own ``TimeLimit``
            truncation always applies too).
        seed: seeds the learner's generator (exploration, tie-breaking) and the env's first
            ``reset``. Same seed, same env → same Q table.
        log_interval: dump the logger every this many episodes (and at the end of ``learn``).
        tensorboard_log: folder for TensorBoard events (a run subfolder ``<tb_log_name>_<n>`` is made
            per ``learn`` call, as SB3 does); ignored if a logger was set with :meth:`set_logger`.
        verbose: 0 silent, 1 also print the logger's table to stdout.
        logger: an SB3 logger to use (same as calling :meth:`set_logger`), e.g.
            ``stable_baselines3.common.logger.configure(folder, ["stdout", "csv", "tensorboard"])``.
        n_states: ``S`` for a model without an env (set from the env otherwise).
        n_actions: ``A`` for a model without an env.

    Raises:
        ValueError: on out-of-range hyper-parameters or non-``Discrete`` spaces.
        TypeError: ``env`` is a vectorised env or not a ``gymnasium.Env``.
    """

    def __init__(
        self,
        env: gym.Env | str | None,
        learning_rate: float = 0.5,
        gamma: float = 0.999,
        exploration_initial_eps: float = 0.4,
        exploration_decay: float = 0.99,
        exploration_final_eps: float = 0.0,
        max_episode_steps: int | None = None,
        seed: int | None = None,
        log_interval: int = 20,
        tensorboard_log: str | os.PathLike[str] | None = None,
        verbose: int = 0,
        logger: Logger | None = None,
        *,
        n_states: int | None = None,
        n_actions: int | None = None,
    ) -> None:
        if not 0.0 < learning_rate <= 1.0:
            raise ValueError(f"learning_rate: expected a step size in (0, 1], got {learning_rate}")
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma: expected a discount in [0, 1], got {gamma}")
        for name, value in (
            ("exploration_initial_eps", exploration_initial_eps),
            ("exploration_decay", exploration_decay),
            ("exploration_final_eps", exploration_final_eps),
        ):
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name}: expected a value in [0, 1], got {value}")
        if max_episode_steps is not None and max_episode_steps < 1:
            raise ValueError(
                f"max_episode_steps: expected a positive step count or None, got {max_episode_steps}"
            )
        if log_interval < 1:
            raise ValueError(f"log_interval: expected a positive number of episodes, got {log_interval}")
        if isinstance(env, str):
            env = gym.make(env)
        _check_single_env(env)
        self.env: gym.Env[Any, Any] | None = env
        if env is not None:
            n_states, n_actions = _spaces(env)
        if n_states is None or n_actions is None:
            raise ValueError("QLearning: pass an env, or n_states and n_actions for a model without one")
        self.n_states = int(n_states)
        self.n_actions = int(n_actions)
        self.learning_rate = float(learning_rate)
        self.gamma = float(gamma)
        self.exploration_initial_eps = float(exploration_initial_eps)
        self.exploration_decay = float(exploration_decay)
        self.exploration_final_eps = float(exploration_final_eps)
        self.max_episode_steps = max_episode_steps
        self.seed = seed
        self.log_interval = int(log_interval)
        self.tensorboard_log = None if tensorboard_log is None else str(tensorboard_log)
        self.verbose = int(verbose)

        self.q_table: NDArray[np.float64] = np.zeros((self.n_states, self.n_actions))
        """``(S, A)``: the learned action values."""
        self.num_timesteps = 0
        self.exploration_rate = self.exploration_initial_eps
        self._episode_num = 0
        self._rng = np.random.default_rng(seed)
        self._last_obs: int | None = None
        self._seeded_env = False
        self._logger: Logger | None = None
        self._custom_logger = False
        if logger is not None:
            self.set_logger(logger)
        self.ep_info_buffer: deque[dict[str, float]] = deque(maxlen=100)
        self._td_errors: list[float] = []
        self._has_original = False
        self._ep_return = 0.0
        self._ep_original = 0.0
        self._ep_len = 0
        self._start_time = time.time_ns()
        self._num_timesteps_at_start = 0

    # ------------------------------------------------------------------ SB3-like plumbing
    @property
    def logger(self) -> Logger:
        """SB3 logger (configured on the first ``learn`` unless :meth:`set_logger` was called).

        Without a logger or ``tensorboard_log`` it writes no files (:func:`rlhf.callbacks.folderless_logger`:
        stdout if ``verbose``, else nothing), so no ``SB3-<date>`` temp folder is made.
        """
        if self._logger is None:
            self._logger = folderless_logger(self.verbose)
        return self._logger

    def set_logger(self, logger: Logger) -> None:
        """Use this SB3 logger (e.g. ``stable_baselines3.common.logger.configure(folder, ["csv", ...])``)."""
        self._logger = logger
        self._custom_logger = True

    @property
    def n_episodes(self) -> int:
        """Episodes finished since the step count was last reset."""
        return self._episode_num

    def get_env(self) -> gym.Env[Any, Any] | None:
        """The training env (what SB3 callbacks read as ``training_env``)."""
        return self.env

    def set_env(self, env: gym.Env[Any, Any]) -> None:
        """Continue training on another env with the same spaces."""
        _check_single_env(env)
        if _spaces(env) != (self.n_states, self.n_actions):
            raise ValueError(
                f"env: spaces {_spaces(env)} do not match the model's {(self.n_states, self.n_actions)}"
            )
        self.env = env
        self._last_obs = None

    def _setup_callback(self, callback: Any, progress_bar: bool, total: int) -> BaseCallback:
        cb = as_callback(callback) or CallbackList([])
        if progress_bar:
            cb = CallbackList([cb, TqdmCallback(total=total, desc="Q-learning")])
        # SB3 callbacks read num_timesteps, logger and get_env() from their model: duck-typed here.
        cb.init_callback(cast("BaseAlgorithm", self))
        return cb

    # ------------------------------------------------------------------ acting
    def _best_action(self, s: int) -> int:
        """``argmax_a Q(s, a)``, exact ties broken uniformly at random (the learner's generator)."""
        row = self.q_table[s]
        best = np.flatnonzero(row == row.max())
        if best.size == 1:
            return int(best[0])
        return int(best[self._rng.integers(best.size)])

    def _act(self, s: int) -> int:
        if self.exploration_rate > 0.0 and self._rng.random() < self.exploration_rate:
            return int(self._rng.integers(self.n_actions))
        return self._best_action(s)

    def _reset_env(self) -> int:
        assert self.env is not None
        if not self._seeded_env and self.seed is not None:
            obs, _ = self.env.reset(seed=self.seed)
        else:
            obs, _ = self.env.reset()
        self._seeded_env = True
        return self._state_of(obs)

    def _state_of(self, obs: Any) -> int:
        states, _ = observation_to_states(obs, self.n_states)
        if states.shape != (1,):
            raise ValueError(f"QLearning: expected one observation from the env, got shape {np.shape(obs)}")
        return int(states[0])

    # ------------------------------------------------------------------ learning
    def learn(
        self,
        total_timesteps: int,
        callback: Any = None,
        log_interval: int | None = None,
        tb_log_name: str = "QLearning",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> QLearning:
        """Run ``total_timesteps`` environment steps of Q-learning.

        Args:
            total_timesteps: number of env steps (≥ 0).
            callback: an SB3 ``BaseCallback``, a list of them, or a function ``(locals, globals) -> bool``.
            log_interval: episodes between logger dumps (default: the constructor's).
            tb_log_name: TensorBoard run name (subfolder ``<tb_log_name>_<n>`` of ``tensorboard_log``).
            reset_num_timesteps: start the step count (and ε) from 0; False continues a previous run.
            progress_bar: show a tqdm bar over the steps.

        Returns:
            ``self``.
        """
        if (
            isinstance(total_timesteps, bool)
            or int(total_timesteps) != total_timesteps
            or total_timesteps < 0
        ):
            raise ValueError(f"total_timesteps: expected a non-negative integer, got {total_timesteps}")
        if self.env is None:
            raise ValueError(
                "QLearning.learn: the model has no env; pass one to the constructor or set_env()"
            )
        total_timesteps = int(total_timesteps)
        interval = self.log_interval if log_interval is None else int(log_interval)
        if interval < 1:
            raise ValueError(f"log_interval: expected a positive number of episodes, got {log_interval}")
        if not self._custom_logger:
            self._logger = (
                folderless_logger(self.verbose)
                if self.tensorboard_log is None
                else configure_logger(self.verbose, self.tensorboard_log, tb_log_name, reset_num_timesteps)
            )
        if reset_num_timesteps:
            self.num_timesteps = 0
            self._episode_num = 0
            self.exploration_rate = self.exploration_initial_eps
            self._last_obs = None
            self.ep_info_buffer.clear()
        start_steps = self.num_timesteps
        target = self.num_timesteps + total_timesteps
        callback = self._setup_callback(callback, progress_bar, total_timesteps)
        self._start_time = time.time_ns()
        self._num_timesteps_at_start = start_steps
        callback.on_training_start(locals(), globals())
        callback.on_rollout_start()

        if self._last_obs is None:
            self._last_obs = self._reset_env()
            self._ep_return = self._ep_original = 0.0
            self._ep_len = 0
        state = self._last_obs
        self._has_original = False
        while self.num_timesteps < target:
            state, keep_going = self._step(state, callback, interval)
            if not keep_going:
                break
        callback.on_rollout_end()
        self._dump_logs()
        callback.on_training_end()
        return self

    def _step(self, state: int, callback: BaseCallback, interval: int) -> tuple[int, bool]:
        """One env step, its TD update and the episode bookkeeping; returns ``(state, keep going)``."""
        assert self.env is not None
        q = self.q_table
        action = self._act(state)
        obs, reward, terminated, truncated, info = self.env.step(action)
        next_state = self._state_of(obs)
        reward = float(reward)
        td_target = reward if terminated else reward + self.gamma * q[next_state].max()
        td_error = td_target - q[state, action]
        q[state, action] += self.learning_rate * td_error
        self._td_errors.append(abs(td_error))
        self.num_timesteps += 1
        self._ep_return += reward
        self._ep_len += 1
        if "original_reward" in info:
            self._has_original = True
            self._ep_original += float(info["original_reward"])
        self.exploration_rate = max(
            self.exploration_final_eps, self.exploration_rate * self.exploration_decay
        )
        cap = self.max_episode_steps
        done = bool(terminated or truncated or (cap is not None and self._ep_len >= cap))
        callback.update_locals(
            {
                "self": self,
                "state": state,
                "action": action,
                "obs": obs,
                "reward": reward,
                "terminated": terminated,
                "truncated": truncated,
                "info": info,
                "done": done,
                "infos": [info],
                "dones": np.array([done]),
            }
        )
        keep_going = bool(callback.on_step())
        if done:
            self._end_episode(interval)
            next_state = self._reset_env()
        self._last_obs = next_state
        return next_state, keep_going

    def _end_episode(self, interval: int) -> None:
        episode: dict[str, float] = {"r": self._ep_return, "l": self._ep_len}
        if self._has_original:
            episode["true_r"] = self._ep_original
        self.ep_info_buffer.append(episode)
        self._episode_num += 1
        if self._episode_num % interval == 0:
            self._dump_logs()
        self._ep_return = self._ep_original = 0.0
        self._ep_len = 0

    def _dump_logs(self) -> None:
        logger = self.logger
        elapsed = max((time.time_ns() - self._start_time) / 1e9, 1e-9)
        logger.record("time/episodes", self._episode_num, exclude="tensorboard")
        if self.ep_info_buffer:
            logger.record("rollout/ep_rew_mean", float(np.mean([e["r"] for e in self.ep_info_buffer])))
            logger.record("rollout/ep_len_mean", float(np.mean([e["l"] for e in self.ep_info_buffer])))
            true = [e["true_r"] for e in self.ep_info_buffer if "true_r" in e]
            if true:
                logger.record("rollout/ep_true_rew_mean", float(np.mean(true)))
        logger.record("rollout/exploration_rate", self.exploration_rate)
        if self._td_errors:
            logger.record("train/td_error_mean", float(np.mean(self._td_errors)))
            self._td_errors.clear()
        logger.record("time/fps", int((self.num_timesteps - self._num_timesteps_at_start) / elapsed))
        logger.record("time/time_elapsed", int(elapsed), exclude="tensorboard")
        logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        logger.dump(step=self.num_timesteps)

    # ------------------------------------------------------------------ policy
    def greedy_policy(self, tol: float = GREEDY_TIE_TOL) -> TabularPolicy:
        """Greedy in Q (:func:`rlhf.planning.greedy_policy`): uniform over the actions within ``tol`` of
        ``max_a Q(s, a)``; unvisited states (all 0) are uniform. ``.probabilities`` is the table."""
        if not tol >= 0:
            raise ValueError(f"tol: expected a non-negative tie tolerance, got {tol}")
        return TabularPolicy(greedy_policy(self.q_table, tol))

    def predict(
        self,
        observation: Any,
        state: tuple[NDArray[Any], ...] | None = None,
        episode_start: NDArray[Any] | None = None,
        deterministic: bool = False,
    ) -> tuple[NDArray[np.int64], tuple[NDArray[Any], ...] | None]:
        """SB3's policy contract (see :mod:`rlhf.policies` for the accepted observations).

        ``deterministic=True``: ``argmax_a Q`` (first index on ties), a fixed function of the state.
        ``deterministic=False``: ε-greedy with the current exploration rate and random tie-breaking,
        as during training.
        """
        del episode_start
        states, vectorized = observation_to_states(observation, self.n_states)
        if deterministic:
            actions = np.argmax(self.q_table[states], axis=1)
        else:
            actions = np.array([self._act(int(s)) for s in states], dtype=np.int64)
        actions = actions.astype(np.int64)
        return (actions if vectorized else actions.reshape(())), state

    # ------------------------------------------------------------------ persistence
    def _config(self) -> dict[str, Any]:
        return {
            "format_version": FORMAT_VERSION,
            "class": type(self).__name__,
            "n_states": self.n_states,
            "n_actions": self.n_actions,
            **{k: getattr(self, k) for k in _CONSTRUCTOR},
            "num_timesteps": self.num_timesteps,
            "exploration_rate": self.exploration_rate,
            "episodes": self._episode_num,
        }

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the folder ``path`` (``config.json`` + ``arrays.npz`` with ``q_table``), atomically.

        Returns:
            The folder written.
        """
        path = Path(path)
        with atomic_folder(path) as folder:
            write_folder(folder, self._config(), {"q_table": self.q_table})
        return path

    @classmethod
    def load(
        cls, path: str | os.PathLike[str], env: gym.Env[Any, Any] | str | None = None, **kwargs: Any
    ) -> QLearning:
        """Load a model written by :meth:`save` (no pickles).

        Args:
            path: the folder.
            env: env to continue training on (optional; ``predict`` works without one).
            **kwargs: override constructor arguments (e.g. ``tensorboard_log``, ``verbose``).

        Raises:
            ValueError: if the folder is not a saved Q-learning model or the env's spaces do not match.
        """
        path = Path(path)
        config = read_config(path, cls.__name__, FORMAT_VERSION)
        q_table = np.array(read_arrays(path, ["q_table"])["q_table"], dtype=np.float64)
        missing = [
            k
            for k in ("n_states", "n_actions", "num_timesteps", "exploration_rate", "episodes", *_CONSTRUCTOR)
            if k not in config
        ]
        if missing:
            raise ValueError(f"{path}: the config lacks {', '.join(missing)}")
        if q_table.shape != (config["n_states"], config["n_actions"]):
            raise ValueError(f"{path}: q_table shape {q_table.shape} does not match the config")
        params = {k: config[k] for k in _CONSTRUCTOR}
        params.update(kwargs)
        try:
            model = cls(env, n_states=config["n_states"], n_actions=config["n_actions"], **params)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{path}: {e}") from None
        if (model.n_states, model.n_actions) != q_table.shape:
            raise ValueError(
                f"env: spaces {(model.n_states, model.n_actions)} do not match the saved {q_table.shape}"
            )
        model.q_table[:] = q_table
        model.num_timesteps = int(config["num_timesteps"])
        model.exploration_rate = float(config["exploration_rate"])
        model._episode_num = int(config["episodes"])
        return model


def _check_single_env(env: Any) -> None:
    if isinstance(env, VecEnv):
        raise TypeError(
            f"env: QLearning steps a single gymnasium.Env, got a vectorised {type(env).__name__}; pass one env "
            "(e.g. gym.make(env_id)), not a VecEnv"
        )
    if env is not None and not isinstance(env, gym.Env):
        raise TypeError(f"env: expected a gymnasium.Env or an env id, got {type(env).__name__}")


def _spaces(env: gym.Env) -> tuple[int, int]:
    if not isinstance(env.observation_space, gym.spaces.Discrete):
        raise ValueError(f"env: QLearning needs a Discrete observation space, got {env.observation_space}")
    if not isinstance(env.action_space, gym.spaces.Discrete):
        raise ValueError(f"env: QLearning needs a Discrete action space, got {env.action_space}")
    return int(env.observation_space.n), int(env.action_space.n)
