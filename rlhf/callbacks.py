"""Learning curves under the **true** reward, for :class:`rlhf.qlearning.QLearning` and SB3 algorithms.

:class:`PolicyEvaluationCallback` is an SB3 :class:`~stable_baselines3.common.callbacks.BaseCallback`.
Every ``eval_freq`` environment steps it takes the agent's current greedy policy as an ``(S, A)``
table and scores it exactly (:class:`rlhf.evaluation.PolicyEvaluator`, a linear solve, no rollouts)
under the true reward — whatever reward the agent is trained on (a learned ``r̂``, ``Â*``, ...). It
records ``eval/scaled_return`` and ``eval/mean_reward`` (SB3's ``EvalCallback`` key; here the exact
average true return over the start states) on the model's logger and keeps the curve
(:attr:`~PolicyEvaluationCallback.timesteps`, :attr:`~PolicyEvaluationCallback.scaled_returns`).

How the greedy policy is read from the model:

* :class:`~rlhf.qlearning.QLearning` (anything with ``q_table``): the maximum-entropy greedy policy of
  the Q table (uniform over actions within ``tie_tol`` of the max; unvisited states are uniform);
* anything with ``probabilities`` (:class:`rlhf.policies.TabularPolicy`): that table;
* an SB3 model (DQN, PPO, ...): ``model.predict(np.arange(S), deterministic=True)`` — SB3 one-hot
  encodes the ``Discrete`` observations itself — as a deterministic table;
* or any ``policy_fn(model) -> (S, A)`` you pass.

:func:`area_above_curve` (AAC, thesis Fig. 10) summarises a curve's sample efficiency.
:func:`folderless_logger` is the SB3 logger the package uses when the caller gives no folder: SB3's own
default (``configure(None, ...)``) creates an empty ``SB3-<date>`` folder in the system temp directory
on every run.
"""

from __future__ import annotations

import sys
from collections import deque
from typing import TYPE_CHECKING, Any, Callable, Protocol, Sequence, Union, cast, runtime_checkable

import numpy as np
from numpy.typing import NDArray
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback
from stable_baselines3.common.logger import HumanOutputFormat, KVWriter, Logger

from rlhf.evaluation import PolicyEvaluator
from rlhf.planning import GREEDY_TIE_TOL, greedy_policy, scaled_return
from rlhf.types import PolicyTable

if TYPE_CHECKING:
    from stable_baselines3.common.base_class import BaseAlgorithm

__all__ = [
    "CallbackLike",
    "PolicyEvaluationCallback",
    "QTableAgent",
    "TqdmCallback",
    "TrueRewardCallback",
    "area_above_curve",
    "as_callback",
    "current_policy_table",
    "folderless_logger",
    "init_callback",
]

#: What every ``learn(..., callback=)`` here takes, as SB3's ``learn`` does: an SB3 callback, a list of
#: them, a function ``(locals, globals) -> bool`` or nothing.
CallbackLike = Union[None, BaseCallback, Callable[[dict[str, Any], dict[str, Any]], bool], list[BaseCallback]]


def as_callback(callback: CallbackLike) -> BaseCallback | None:
    """``callback`` as one SB3 callback, not yet bound to a model (``None`` stays ``None``).

    Raises:
        TypeError: ``callback`` is none of the accepted kinds.
    """
    if callback is None or isinstance(callback, BaseCallback):
        return callback
    if isinstance(callback, list):
        return CallbackList(callback)
    if callable(callback):
        return ConvertCallback(callback)
    raise TypeError(
        f"callback: expected an SB3 BaseCallback, a list or a function, got {type(callback).__name__}"
    )


def init_callback(host: object, callback: CallbackLike) -> BaseCallback | None:
    """:func:`as_callback`, initialised with ``host`` as its model (``None`` stays ``None``).

    SB3 callbacks read ``num_timesteps``, ``logger`` and ``get_env()`` from their model; the learners,
    Q-learning and the online loop offer those three, so they host SB3 callbacks as SB3's algorithms do.
    """
    cb = as_callback(callback)
    if cb is None:
        return None
    cb.init_callback(cast("BaseAlgorithm", host))  # duck-typed: host has num_timesteps, logger, get_env
    return cb


def folderless_logger(verbose: int = 0) -> Logger:
    """An SB3 logger that writes no files: the table on stdout if ``verbose >= 1``, else nothing.

    What :class:`~rlhf.qlearning.QLearning` and :func:`~rlhf.sb3_agents.train_sb3` use when the caller
    names neither a logger nor a TensorBoard folder (SB3 would make an ``SB3-<date>`` temp folder).
    """
    formats: list[KVWriter] = [HumanOutputFormat(sys.stdout)] if verbose >= 1 else []
    return Logger(folder=None, output_formats=formats)


@runtime_checkable
class QTableAgent(Protocol):
    """An agent that acts greedily in an ``(S, A)`` table of Q-values (e.g. :class:`rlhf.qlearning.QLearning`)."""

    @property
    def q_table(self) -> NDArray[np.float64]: ...


@runtime_checkable
class Predictor(Protocol):
    """SB3's ``PolicyPredictor``: ``predict(observation, state, episode_start, deterministic)``."""

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = False
    ) -> tuple[Any, Any]: ...


def current_policy_table(
    model: QTableAgent | PolicyTable | Predictor,
    n_states: int,
    n_actions: int,
    tie_tol: float = GREEDY_TIE_TOL,
) -> NDArray[np.float64]:
    """The policy ``model`` acts by now, as an ``(S, A)`` table.

    * a :class:`QTableAgent` (:class:`~rlhf.qlearning.QLearning`): :func:`rlhf.planning.greedy_policy` of
      its Q table (uniform over actions within ``tie_tol`` of the max; unvisited states are uniform);
    * a policy object with ``probabilities`` (:class:`~rlhf.policies.TabularPolicy`): that table;
    * anything else with SB3's ``predict`` (DQN, PPO, ...): ``predict(np.arange(S), deterministic=True)``
      — SB3 one-hot encodes ``Discrete`` observations itself — as a deterministic table.

    Raises:
        ValueError: if the table has the wrong shape or ``predict`` returns out-of-range actions.
    """
    if isinstance(model, QTableAgent):
        table = greedy_policy(np.asarray(model.q_table), tie_tol)
    elif isinstance(model, PolicyTable):
        table = np.asarray(model.probabilities, dtype=np.float64)
    else:
        actions, _ = model.predict(np.arange(n_states), deterministic=True)
        actions = np.asarray(actions).reshape(-1).astype(np.int64)
        if actions.shape != (n_states,) or actions.min() < 0 or actions.max() >= n_actions:
            raise ValueError(
                f"model.predict on all {n_states} states returned actions of shape {actions.shape} "
                f"with range [{actions.min()}, {actions.max()}]; expected ({n_states},) in [0, {n_actions})"
            )
        table = np.zeros((n_states, n_actions))
        table[np.arange(n_states), actions] = 1.0
    if table.shape != (n_states, n_actions):
        raise ValueError(f"greedy policy: expected shape ({n_states}, {n_actions}), got {table.shape}")
    return table


def area_above_curve(
    scaled_returns: NDArray[np.float64] | Sequence[float],
    timesteps: NDArray[np.floating] | NDArray[np.integer] | Sequence[float] | None = None,
    clip: tuple[float, float] | None = (-1.0, 1.0),
) -> float:
    """AAC: the area above a scaled-return learning curve and below 1, per unit of the x axis.

    With ``y_i = clip(scaled_returns[i], *clip)`` and ``n`` points,

        ``AAC = trapz(1 − y, x) / (x[-1] − x[0])``,   ``x = timesteps`` (default ``0, 1, …, n − 1``),

    i.e. the mean of ``1 − y`` under the trapezoidal rule. 0 = optimal from the first evaluation on,
    1 = as good as uniform random throughout, 2 = at or below ``−1`` throughout (with the default
    clip); lower is more sample-efficient. Dividing by the x range makes curves with different budgets
    or numbers of points comparable. The reference (REFERENCE A5, ``generate_fig_6``) reports
    ``80 − trapz(curve, dx=1)`` over 81 evenly spaced points, which is ``(n − 1) · AAC`` = ``80 · AAC``
    here. A single point gives ``1 − y_0``.

    Args:
        scaled_returns: ``(n,)`` the curve.
        timesteps: ``(n,)`` increasing x positions (env steps), or None for evenly spaced points.
        clip: ``(low, high)`` bounds applied to the curve first (the reference clips to ``[−1, 1]``,
            since scaled returns are unbounded below), or None.

    Raises:
        ValueError: on an empty or non-finite curve, mismatched or non-increasing ``timesteps``, or
            ``low ≥ high``.
    """
    y = np.asarray(scaled_returns, dtype=np.float64)
    if y.ndim != 1 or y.size == 0:
        raise ValueError(f"scaled_returns: expected a non-empty (n,) curve, got shape {y.shape}")
    if not np.all(np.isfinite(y)):
        raise ValueError("scaled_returns: contains NaN or infinite values")
    if clip is not None:
        low, high = clip
        if not low < high:
            raise ValueError(f"clip: expected low < high, got {clip}")
        y = np.clip(y, low, high)
    if y.size == 1:
        return float(1.0 - y[0])
    if timesteps is None:
        x = np.arange(y.size, dtype=np.float64)
    else:
        x = np.asarray(timesteps, dtype=np.float64)
        if x.shape != y.shape:
            raise ValueError(f"timesteps: expected shape {y.shape}, got {x.shape}")
        if not np.all(np.diff(x) > 0):
            raise ValueError("timesteps: expected strictly increasing x positions")
    gap = 1.0 - y
    area = float(np.sum(0.5 * (gap[1:] + gap[:-1]) * np.diff(x)))
    return area / float(x[-1] - x[0])


class PolicyEvaluationCallback(BaseCallback):
    """Score the current greedy policy under the true reward every ``eval_freq`` env steps.

    Args:
        evaluator: exact evaluator of the true MDP (:meth:`PolicyEvaluator.from_mdp`).
        eval_freq: env steps between evaluations (counted as ``model.num_timesteps``, i.e. summed
            over vectorised envs).
        tie_tol: tie tolerance for Q tables.
        policy_fn: optional ``model -> (S, A)`` policy table, overriding :func:`current_policy_table`.
        eval_at_start: also evaluate before the first step (the curve then starts at step 0).
        eval_at_end: also evaluate when training ends, if the last evaluation is older.
        log_prefix: logger key prefix (``eval/scaled_return``, ``eval/mean_reward``).
        dump: dump the logger after each evaluation, so every point reaches TensorBoard/CSV.
        verbose: 1 prints each evaluation.

    Attributes:
        timesteps: env steps of each evaluation.
        scaled_returns: scaled return of each evaluation.
        average_returns: average return (over D0) of each evaluation.
    """

    def __init__(
        self,
        evaluator: PolicyEvaluator,
        eval_freq: int,
        tie_tol: float = GREEDY_TIE_TOL,
        policy_fn: Callable[[Any], NDArray[np.float64]] | None = None,
        eval_at_start: bool = True,
        eval_at_end: bool = True,
        log_prefix: str = "eval",
        dump: bool = True,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        if isinstance(eval_freq, bool) or int(eval_freq) != eval_freq or eval_freq < 1:
            raise ValueError(f"eval_freq: expected a positive number of env steps, got {eval_freq}")
        if not tie_tol >= 0:
            raise ValueError(f"tie_tol: expected a non-negative tie tolerance, got {tie_tol}")
        self.evaluator = evaluator
        self.eval_freq = int(eval_freq)
        self.tie_tol = float(tie_tol)
        self.policy_fn = policy_fn
        self.eval_at_start = eval_at_start
        self.eval_at_end = eval_at_end
        self.log_prefix = log_prefix
        self.dump = dump
        self.timesteps: list[int] = []
        self.scaled_returns: list[float] = []
        self.average_returns: list[float] = []
        self._next_eval = 0

    # ------------------------------------------------------------------ results
    @property
    def curve(self) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        """``(timesteps (n,), scaled_returns (n,))``."""
        return np.asarray(self.timesteps, dtype=np.int64), np.asarray(self.scaled_returns, dtype=np.float64)

    def aac(self, clip: tuple[float, float] | None = (-1.0, 1.0)) -> float:
        """:func:`area_above_curve` of the recorded curve (x = env steps)."""
        return area_above_curve(self.scaled_returns, self.timesteps, clip)

    # ------------------------------------------------------------------ evaluation
    def policy_table(self) -> NDArray[np.float64]:
        """The policy the model acts by now, ``(S, A)`` (:func:`current_policy_table` or ``policy_fn``)."""
        if self.policy_fn is not None:
            return np.asarray(self.policy_fn(self.model), dtype=np.float64)
        return current_policy_table(
            self.model, self.evaluator.n_states, self.evaluator.n_actions, self.tie_tol
        )

    def evaluate(self) -> float:
        """Evaluate now, record the point, and return its scaled return."""
        policy = self.policy_table()
        average = self.evaluator.average_return(policy)
        scaled = scaled_return(average, self.evaluator.optimal_return, self.evaluator.random_return)
        self.timesteps.append(int(self.num_timesteps))
        self.scaled_returns.append(float(scaled))
        self.average_returns.append(float(average))
        self.logger.record(f"{self.log_prefix}/scaled_return", float(scaled))
        self.logger.record(f"{self.log_prefix}/mean_reward", float(average))
        if self.dump:
            self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
            self.logger.dump(self.num_timesteps)
        if self.verbose >= 1:
            print(f"step {self.num_timesteps}: scaled return {scaled:.4f}, average return {average:.3f}")
        return float(scaled)

    def _on_training_start(self) -> None:
        # A continued run (``reset_num_timesteps=False``) starts where the last evaluation was: no
        # second point at the same step, so the curve stays strictly increasing in x.
        if self.eval_at_start and (not self.timesteps or self.timesteps[-1] < self.num_timesteps):
            self.evaluate()
        self._next_eval = self.num_timesteps + self.eval_freq

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next_eval:
            self.evaluate()
            while self._next_eval <= self.num_timesteps:
                self._next_eval += self.eval_freq
        return True

    def _on_training_end(self) -> None:
        if self.eval_at_end and (not self.timesteps or self.timesteps[-1] < self.num_timesteps):
            self.evaluate()


class TqdmCallback(BaseCallback):
    """A tqdm progress bar over env steps (plain tqdm; SB3's own bar needs ``rich``).

    Args:
        total: steps of the ``learn`` call.
        desc: label shown before the bar.
        disable: hide the bar (e.g. when stdout is not a terminal).
    """

    def __init__(self, total: int, desc: str = "training", disable: bool | None = None) -> None:
        super().__init__(0)
        self.total = int(total)
        self.desc = desc
        self.disable = disable
        self._bar: Any = None
        self._start = 0

    def _on_training_start(self) -> None:
        from tqdm.auto import tqdm

        self._start = self.num_timesteps
        self._bar = tqdm(total=self.total, desc=self.desc, unit="step", disable=self.disable, leave=False)

    def _on_step(self) -> bool:
        if self._bar is not None:
            self._bar.n = min(self.total, self.num_timesteps - self._start)
            if self.n_calls % 256 == 0:
                self._bar.refresh()
        return True

    def _on_training_end(self) -> None:
        if self._bar is not None:
            self._bar.n = min(self.total, self.num_timesteps - self._start)
            self._bar.close()
            self._bar = None


class TrueRewardCallback(BaseCallback):
    """Log ``rollout/ep_true_rew_mean``: the mean true return of the last ``window`` training episodes.

    Reads ``info["original_reward"]`` (the env's own reward, kept by
    :class:`rlhf.wrappers.LearnedRewardWrapper`) from each sub-environment at every step; an agent
    trained on a learned reward then shows both its learned-reward ``rollout/ep_rew_mean`` (SB3's) and
    the true one. Steps without ``original_reward`` are ignored.

    Attributes:
        episode_returns: true returns of the last ``window`` finished episodes.
    """

    def __init__(self, window: int = 100, key: str = "rollout/ep_true_rew_mean") -> None:
        super().__init__(0)
        self.key = key
        self.episode_returns: deque[float] = deque(maxlen=int(window))
        self._running: NDArray[np.float64] = np.zeros(0)

    def _on_step(self) -> bool:
        infos = self.locals.get("infos", [])
        dones = np.asarray(self.locals.get("dones", np.zeros(len(infos), dtype=bool)), dtype=bool)
        if self._running.shape != (len(infos),):
            self._running = np.zeros(len(infos))
        ended = False
        for i, info in enumerate(infos):
            if "original_reward" in info:
                self._running[i] += float(info["original_reward"])
            if dones[i]:
                self.episode_returns.append(float(self._running[i]))
                self._running[i] = 0.0
                ended = True
        if ended:
            self._record()
        return True

    def _on_rollout_end(self) -> None:
        self._record()

    def _record(self) -> None:
        if self.episode_returns:
            self.logger.record(self.key, float(np.mean(self.episode_returns)))
