"""Neural plug-ins of the online loop (:mod:`rlhf.loop`) for any env with ``Box``/``Discrete`` observations
and ``Discrete`` actions (CartPole, Acrobot, …): no tabular MDP needed.

* :class:`NeuralEnsemble` — one of :mod:`rlhf.learners.neural`'s learners (``n_members`` members, each on
  its own bootstrap resample) as the loop's :class:`~rlhf.loop.OnlineRewardModel`: ``update`` continues
  training from the current weights on every pair labelled so far (warm start), ``member_logits`` gives
  each member's log-odds of candidate pairs for the query selectors (:class:`~rlhf.queries.PairScorer`),
  and ``action_values`` the reward it believes in (r̂, or Â* for the advantage learner), which
  :class:`rlhf.wrappers.ActionValueReward` hands to an RL agent;
* :class:`SB3RewardAgent` — any SB3 algorithm trained on that learned reward in a
  :class:`~rlhf.wrappers.LearnedRewardVecEnv`, training continued (not restarted) every round;
* :class:`GreedyNeuralAgent` — ``argmax_a`` of the model's action values: greedy Â* (thesis §7), no RL.

Logits by preference model (``β`` = the learner's):

==================  ==========================  =============================  ==============================
model               NeuralRewardLearner (r̂)     NeuralRegretLearner (r̂, Q)     NeuralAdvantageLearner (Â*)
==================  ==========================  =============================  ==============================
``fitted``          ``β Δ Σ r̂``                 ``β Δ Σ (r̂ + γṼ(s') − Ṽ(s))``   ``β Δ Σ Â*``
``regret``          refused (no ``A*_r̂``)       = fitted (regret logits)        = fitted (regret logits)
``partial_return``  = fitted                    ``β Δ Σ r̂`` (its reward head)   = fitted
==================  ==========================  =============================  ==============================

(``Δ`` = first segment minus second; absorbing transitions contribute 0.) A partial-return r̂ has no
optimal advantage without a transition model, so regret-aware selection (BALD on regret logits) needs
the regret or the advantage learner.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol, cast, runtime_checkable

import numpy as np
import torch
from numpy.typing import NDArray

from rlhf.learners.neural import GreedyActionPolicy, NeuralLearner, NeuralRegretLearner, NeuralRewardLearner
from rlhf.loop import OnlineRewardModel
from rlhf.models.batch import SegmentBatch
from rlhf.models.neural import ActionHeads, ScoreEnsemble, member_differences
from rlhf.models.rollout_batch import rollout_pairs
from rlhf.queries import LOGIT_MODELS, LogitModel
from rlhf.rollouts import PolicyPredictor, RolloutPreferences, RolloutSegments
from rlhf.wrappers import ActionValueReward, ActionValues, LearnedRewardVecEnv

if TYPE_CHECKING:
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.vec_env import VecEnv

__all__ = ["GreedyNeuralAgent", "NeuralEnsemble", "SB3RewardAgent"]


class NeuralEnsemble:
    """A neural learner as the loop's reward model (module docstring).

    Args:
        learner: a :class:`~rlhf.learners.neural.NeuralLearner` (its ``n_members`` is the ensemble size;
            ``n_members >= 2`` for the disagreement and regret-aware selectors to see any disagreement).
        first_round_epochs: most epochs in round 0 (default: the learner's ``n_epochs``); with
            early stopping on the held-out split, a bound, not a count.
        epochs_per_round: most epochs in later rounds (default: the learner's ``n_epochs``).
    """

    def __init__(
        self,
        learner: NeuralLearner,
        *,
        first_round_epochs: int | None = None,
        epochs_per_round: int | None = None,
    ) -> None:
        if not isinstance(learner, NeuralLearner):
            raise TypeError(f"NeuralEnsemble: expected a NeuralLearner, got {type(learner).__name__}")
        for name, value in (
            ("first_round_epochs", first_round_epochs),
            ("epochs_per_round", epochs_per_round),
        ):
            if value is not None and value < 1:
                raise ValueError(f"NeuralEnsemble: {name} must be >= 1 or None, got {value}")
        self.learner = learner
        self.first_round_epochs = first_round_epochs or learner.n_epochs
        self.epochs_per_round = epochs_per_round or learner.n_epochs
        self.n_updates = 0

    # ----------------------------------------------------------------- OnlineRewardModel
    def update(self, preferences: RolloutPreferences, rng: np.random.Generator, first_round: bool) -> None:
        """Continue training from the current weights on all pairs labelled so far (the learner's own
        seeded generator draws the split, minibatches and bootstrap weights, so ``rng`` is unused)."""
        if len(preferences) == 0:
            return
        self.learner.n_epochs = self.first_round_epochs if first_round else self.epochs_per_round
        self.learner.learn(preferences)
        self.n_updates += 1

    def member_logits(
        self, first: RolloutSegments, second: RolloutSegments, model: LogitModel
    ) -> NDArray[np.float64]:
        """``(k, N)``: each member's ``β`` × score difference under ``model`` (table in the module docstring).

        Raises:
            ValueError: an unknown model, or ``"regret"`` for a partial-return reward learner.
        """
        if model not in LOGIT_MODELS:
            raise ValueError(f"model: expected one of {LOGIT_MODELS}, got {model!r}")
        learner = self.learner
        if model == "regret" and type(learner) is NeuralRewardLearner:
            raise ValueError(
                "regret logits need a model of A*: a NeuralRewardLearner's r̂ has no A*_r̂ without a "
                "transition model; use NeuralRegretLearner or NeuralAdvantageLearner (methods *_regret, "
                "greedy_advantage_*) or a selector on the fitted model (disagreement, mutual_information)"
            )
        n = len(first)
        if n == 0:
            return np.zeros((learner.n_members, 0))
        pairs = rollout_pairs(
            RolloutPreferences(first, second, np.full(n, 0.5)), learner.encoder, learner.device
        )
        with torch.no_grad():
            if model == "partial_return" and isinstance(learner, NeuralRegretLearner):
                diffs = _reward_sums(learner.model, pairs.first) - _reward_sums(learner.model, pairs.second)
            else:
                diffs, _ = member_differences(learner.model, pairs)
        return np.asarray(learner.beta * diffs.to(torch.float64).cpu().numpy(), dtype=np.float64)

    # ----------------------------------------------------------------- readings
    def action_values(self, observations: Any) -> NDArray[np.float64]:
        """``(n, A)``: the members' mean r̂(o, ·) (Â*(o, ·) for the advantage learner)."""
        return self.learner.action_values(observations)

    def greedy_policy(self) -> GreedyActionPolicy:
        """``argmax_a`` of :meth:`action_values` (greedy Â* for the advantage learner)."""
        return GreedyActionPolicy(self.learner)


def _reward_sums(score: Any, batch: SegmentBatch) -> torch.Tensor:
    """``(k, N)``: every member's ``Σ_t r̂(o_t, a_t)`` over unmasked transitions (its action heads)."""
    members = list(score.members) if isinstance(score, ScoreEnsemble) else [score]
    out = []
    for m in members:
        heads = cast("ActionHeads", m)
        r = heads.action_scores(batch.observations).gather(-1, batch.actions[..., None])[..., 0]
        out.append((r.to(torch.float64) * batch.mask).sum(dim=1))
    return torch.stack(out)


def _reward_source(model: OnlineRewardModel, who: str) -> ActionValues:
    if not isinstance(model, ActionValues):
        raise TypeError(f"{who}: needs a model with action_values(observations), got {type(model).__name__}")
    return model


class _ZeroReward:
    """The reward before the first update (the agent is not trained on it)."""

    def __call__(
        self, observations: Any, actions: Any, next_observations: Any, dones: Any
    ) -> NDArray[np.float64]:
        return np.zeros(np.asarray(actions).reshape(-1).shape[0])


class SB3RewardAgent:
    """Any SB3 algorithm trained on the model's learned reward, continuing its training every round.

    Args:
        venv: the SB3 ``VecEnv`` the algorithm trains in (its true reward is kept in
            ``info["original_reward"]``; a ``Monitor`` inside still reports true episode returns).
        make_algorithm: ``wrapped_venv -> algorithm``, e.g. ``lambda v: PPO("MlpPolicy", v, seed=0)``.
        shift: train on ``f(o, a) − max_a' f(o, a')`` (the shifted Â*, Corollary 7.1) instead of ``f``.
        normalize: divide the learned reward by its running standard deviation.
    """

    def __init__(
        self,
        venv: VecEnv,
        make_algorithm: Callable[[VecEnv], BaseAlgorithm],
        *,
        shift: bool = False,
        normalize: bool = True,
    ) -> None:
        self.venv = LearnedRewardVecEnv(venv, _ZeroReward(), normalize=normalize)
        self.algorithm = make_algorithm(self.venv)
        self.shift = bool(shift)
        self.steps_trained = 0
        """Env steps trained so far (SB3 completes its last rollout: PPO in multiples of
        ``n_steps × n_envs``, DQN of ``train_freq × n_envs``)."""

    def improve(self, model: OnlineRewardModel, n_steps: int) -> None:
        self.venv.reward_fn = ActionValueReward(_reward_source(model, "SB3RewardAgent"), shift=self.shift)
        if n_steps > 0:
            self.algorithm.learn(total_timesteps=int(n_steps), reset_num_timesteps=False)
            self.steps_trained = int(self.algorithm.num_timesteps)

    def policy(self) -> PolicyPredictor:
        return cast("PolicyPredictor", self.algorithm)


@runtime_checkable
class GreedyBelief(Protocol):
    """A model whose behaviour is ``argmax_a`` of its action values."""

    def greedy_policy(self) -> PolicyPredictor: ...


class GreedyNeuralAgent:
    """``argmax_a`` of the model's action values — greedy Â* for an advantage learner (thesis §7); no
    env steps (``n_steps`` is ignored)."""

    def __init__(self) -> None:
        self._policy: PolicyPredictor | None = None

    def improve(self, model: OnlineRewardModel, n_steps: int) -> None:
        if not isinstance(model, GreedyBelief):
            raise TypeError(
                f"GreedyNeuralAgent: needs a model with greedy_policy(), got {type(model).__name__}"
            )
        self._policy = model.greedy_policy()

    def policy(self) -> PolicyPredictor:
        if self._policy is None:
            raise RuntimeError("GreedyNeuralAgent: improve() has not run yet")
        return self._policy
