"""Tabular plug-ins of the online loop (:mod:`rlhf.loop`): a bootstrapped ensemble of tabular learners
and two agents.

* :class:`TabularEnsemble` — ``k`` learners of :mod:`rlhf.learners` (an :class:`~rlhf.loop.OnlineRewardModel`
  and a :class:`~rlhf.loop.TabularBelief`); its members' log-odds under the fitted, the regret or the
  partial-return model feed the query selectors (:class:`~rlhf.queries.PairScorer`);
* :class:`GreedyAgent` — greedy on the model's optimal advantage: greedy Â* for an advantage learner
  (thesis §7), the optimal policy of r̂ for a reward learner (``A*_r̂`` planned exactly);
* :class:`SB3Agent` — any SB3 algorithm trained, round after round, on the learned reward.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Literal, cast

import numpy as np
import torch
from numpy.typing import NDArray

from rlhf.learners import AdvantageLearner, PreferenceLearner, RewardLearner
from rlhf.loop import OnlineRewardModel, TabularBelief
from rlhf.models import PairBatch, SegmentBatch
from rlhf.planning import DEFAULT_GAMMA, GREEDY_TIE_TOL, value_iteration
from rlhf.policies import GreedyAdvantagePolicy
from rlhf.queries import LOGIT_MODELS, LogitModel, table_logits
from rlhf.rollouts import PolicyPredictor, RolloutPreferences, RolloutSegments
from rlhf.wrappers import LearnedRewardWrapper, RewardTable, shift_advantage

if TYPE_CHECKING:
    import gymnasium as gym
    from stable_baselines3.common.base_class import BaseAlgorithm

__all__ = ["GreedyAgent", "SB3Agent", "TabularEnsemble"]


class TabularEnsemble:
    """``k`` learners of :mod:`rlhf.learners` on one tabular MDP, each fitted to a bootstrap resample.

    The members differ by their seed (initial parameters where ``init_std > 0``) and by the resample,
    so they disagree where the data do not pin the reward down: a posterior sample for the selectors.

    Args:
        make_learner: ``member_seed -> learner`` (e.g. ``lambda s: ExactRegretLearner(mdp, seed=s)``).
        n_members: ``k``.
        seed: member ``m`` gets seed ``seed · 1000 + m``.
        bootstrap: fit each member to a resample with replacement (else to all pairs).
        n_steps: optimisation steps per round (``None``: the learner's default).
        first_round_steps: steps in round 0 (``None``: ``n_steps``).
        gamma: discount of the ``A*_r̂`` planned for reward learners.
    """

    def __init__(
        self,
        make_learner: Callable[[int], PreferenceLearner[Any]],
        *,
        n_members: int = 4,
        seed: int = 0,
        bootstrap: bool = True,
        n_steps: int | None = None,
        first_round_steps: int | None = None,
        gamma: float = DEFAULT_GAMMA,
    ) -> None:
        if n_members < 1:
            raise ValueError(f"n_members: expected >= 1, got {n_members}")
        self.members = [make_learner(int(seed) * 1000 + m) for m in range(n_members)]
        for m in self.members:
            if not isinstance(m, (AdvantageLearner, RewardLearner)):
                raise TypeError(
                    f"TabularEnsemble: members must be AdvantageLearner or RewardLearner, got {type(m).__name__}"
                )
        self.arrays = self.members[0].arrays
        self.bootstrap, self.gamma = bool(bootstrap), float(gamma)
        self.n_steps, self.first_round_steps = n_steps, first_round_steps

    def update(self, preferences: RolloutPreferences, rng: np.random.Generator, first_round: bool) -> None:
        if len(preferences) == 0:
            return
        dataset = preferences.to_preference_dataset()
        n = len(dataset)
        steps = self.first_round_steps if first_round and self.first_round_steps else self.n_steps
        for member in self.members:
            idx = rng.integers(0, n, size=n) if self.bootstrap else np.arange(n)
            member.learn(dataset.subset(idx), n_steps=steps)

    # ----------------------------------------------------------------- tables
    def _reward(self, member: PreferenceLearner[Any]) -> NDArray[np.float64]:
        if isinstance(member, AdvantageLearner):
            return member.advantage_table
        assert isinstance(member, RewardLearner)
        return member.reward_matrix

    def _advantage(self, member: PreferenceLearner[Any]) -> NDArray[np.float64]:
        if isinstance(member, AdvantageLearner):
            return member.advantage_table
        return self._plan(self._reward(member))

    def _plan(self, reward: NDArray[np.float64]) -> NDArray[np.float64]:
        a = self.arrays
        return np.asarray(value_iteration(a.transition, reward, a.terminal_mask, self.gamma).advantages)

    def reward_table(self) -> NDArray[np.float64]:
        """``(S, A)``: the members' mean r̂ (mean Â* for advantage learners)."""
        return np.asarray(np.mean([self._reward(m) for m in self.members], axis=0))

    def advantage_table(self) -> NDArray[np.float64]:
        """``(S, A)``: mean Â* for advantage learners; ``A*`` of the mean r̂ (planned) for reward learners."""
        if isinstance(self.members[0], AdvantageLearner):
            return self.reward_table()
        return self._plan(self.reward_table())

    # ----------------------------------------------------------------- scores
    def member_logits(
        self, first: RolloutSegments, second: RolloutSegments, model: LogitModel
    ) -> NDArray[np.float64]:
        if model not in LOGIT_MODELS:
            raise ValueError(f"model: expected one of {LOGIT_MODELS}, got {model!r}")
        if model == "fitted":
            return np.stack([self._fitted_logits(m, first, second) for m in self.members])
        tables = [self._advantage(m) if model == "regret" else self._reward(m) for m in self.members]
        betas = np.array([m.beta for m in self.members])[:, None]
        return np.asarray(betas * table_logits(np.stack(tables), first, second))

    @staticmethod
    def _fitted_logits(
        member: PreferenceLearner[Any], first: RolloutSegments, second: RolloutSegments
    ) -> NDArray[np.float64]:
        features = member.model.score.uses_features
        a, d = member.arrays, member.device
        pairs = PairBatch(
            SegmentBatch.from_segments(first.to_segments(), a, d, features),
            SegmentBatch.from_segments(second.to_segments(), a, d, features),
            torch.full((len(first),), 0.5, dtype=torch.float64, device=d),
        )
        with torch.no_grad():
            return np.asarray(member.model.logits(pairs).cpu().numpy(), dtype=np.float64)


# --------------------------------------------------------------------------- agents


def _belief(model: OnlineRewardModel, who: str) -> TabularBelief:
    if not isinstance(model, TabularBelief):
        raise TypeError(
            f"{who}: needs a model with reward_table() and advantage_table(), got {type(model).__name__}"
        )
    return model


class GreedyAgent:
    """Greedy on the model's optimal advantage: greedy Â* (thesis §7), or — for a reward learner,
    whose advantage is ``A*_r̂`` — the optimal policy of r̂ (planning, no env steps)."""

    def __init__(self, tie_tol: float = GREEDY_TIE_TOL, seed: int = 0) -> None:
        self.tie_tol, self.seed = float(tie_tol), int(seed)
        self._policy: GreedyAdvantagePolicy | None = None

    def improve(self, model: OnlineRewardModel, n_steps: int) -> None:
        table = _belief(model, "GreedyAgent").advantage_table()
        self._policy = GreedyAdvantagePolicy(table, self.tie_tol, seed=self.seed)

    def policy(self) -> GreedyAdvantagePolicy:
        if self._policy is None:
            raise RuntimeError("GreedyAgent: improve() has not run yet")
        return self._policy


class SB3Agent:
    """Any SB3 algorithm trained on the model's learned reward (``reward_table()``, or the shifted
    Â* with ``reward="shifted_advantage"``), continuing its training every round.

    Args:
        env: a ``Discrete``-observation env (the algorithm gets it inside a
            :class:`~rlhf.wrappers.LearnedRewardWrapper`).
        make_algorithm: ``wrapped_env -> algorithm``, e.g. ``lambda e: DQN("MlpPolicy", e, seed=0)``.
        reward: which table the agent is trained on.
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        make_algorithm: Callable[[gym.Env[Any, Any]], BaseAlgorithm],
        reward: Literal["reward", "shifted_advantage"] = "reward",
    ) -> None:
        if reward not in ("reward", "shifted_advantage"):
            raise ValueError(f"reward: expected 'reward' or 'shifted_advantage', got {reward!r}")
        n_states, n_actions = int(env.observation_space.n), int(env.action_space.n)  # type: ignore[attr-defined]
        self.wrapper = LearnedRewardWrapper.tabular_reward(env, np.zeros((n_states, n_actions)))
        self.algorithm = make_algorithm(self.wrapper)
        self.reward = reward

    def improve(self, model: OnlineRewardModel, n_steps: int) -> None:
        belief = _belief(model, "SB3Agent")
        table = (
            belief.reward_table() if self.reward == "reward" else shift_advantage(belief.advantage_table())
        )
        self.wrapper.reward = RewardTable(table)
        if n_steps > 0:
            self.algorithm.learn(total_timesteps=int(n_steps), reset_num_timesteps=False)

    def policy(self) -> PolicyPredictor:
        return cast("PolicyPredictor", self.algorithm)
