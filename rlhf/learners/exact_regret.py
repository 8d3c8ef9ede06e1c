"""Learning r̂ with the exact regret model: V*_r̂ re-planned at every step, envelope-theorem gradient."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from rlhf.learners.base import Features, TrainingDefaults
from rlhf.learners.reward import RewardLearner
from rlhf.models import ExactRegret, LinearScore, ScoreModel, TabularScore
from rlhf.models.regret import TransitionFormat
from rlhf.planning import DEFAULT_GAMMA
from rlhf.types import MDPArrays, TabularMDP

__all__ = ["ExactRegretLearner"]


class ExactRegretLearner(RewardLearner[ExactRegret]):
    """Learns r̂ under the regret model with ``V̂ = V*_r̂`` exactly (Eq. 5–6, no policy-set approximation).

    At every step: the exact optimal policy of the current r̂ by policy iteration (warm-started from the
    previous step's), its successor features ψ_V^{π*} held constant, ``V̂ = ψ_V^{π*} · w`` (tabular:
    ``M_{π*} R̂_{π*}``). By the envelope theorem ``V*_w = max_π ψ_V^π · w`` has (sub)gradient
    ``ψ_V^{π*_w}``, so autograd through that gives the exact gradient (:class:`~rlhf.models.ExactRegret`).
    Needs γ < 1.

    Defaults: full-batch Adam, learning rate 0.5 with a 50-step linear warm-up, 500 steps, best-loss
    selection.

    Args:
        mdp: any :class:`~rlhf.types.TabularMDP`.
        features: r̂ linear in the MDP's K features (``"reward"``) or a free table (``"tabular"``).
        gamma: discount of V*, Q* (< 1).
        transition_format: the torch ``P``: ``"auto"``, ``"dense"`` or ``"sparse"``.
        model: an :class:`~rlhf.models.ExactRegret` to fit instead (the arguments above are then ignored).
        init_std: standard deviation of random initial parameters (seeded); 0 = zeros.
        init_params: initial ``w (K,)`` or table ``(S, A)``.
        **kwargs: see :class:`~rlhf.learners.base.PreferenceLearner`.
    """

    def __init__(
        self,
        mdp: TabularMDP | MDPArrays,
        *,
        features: Features = "reward",
        gamma: float = DEFAULT_GAMMA,
        transition_format: TransitionFormat = "auto",
        model: ExactRegret | None = None,
        init_std: float = 0.0,
        init_params: NDArray[np.float64] | None = None,
        **kwargs: Any,
    ) -> None:
        if not (0.0 <= gamma < 1.0):
            raise ValueError(
                f"gamma: the exact regret model needs a discount in [0, 1) (policy iteration), got {gamma}"
            )
        super().__init__(mdp, **kwargs)
        self.init_std = float(init_std)
        self.transition_format: TransitionFormat = transition_format
        if model is None:
            reward = self._build_reward_score(features, init_params, init_std)
            model = ExactRegret(reward, self.arrays, gamma, transition_format)
        self._set_model(model)

    @classmethod
    def training_defaults(cls, score: ScoreModel | None = None) -> TrainingDefaults:
        return TrainingDefaults(learning_rate=0.5, n_steps=500, warmup_steps=50)

    @property
    def gamma(self) -> float:
        return self.model.score.gamma

    @property
    def planning_gamma(self) -> float:
        return self.gamma

    @property
    def reward_score(self) -> LinearScore | TabularScore:
        return self.model.score.reward

    def values(self) -> NDArray[np.float64]:
        """``(S,)``: V*_r̂ under the current parameters."""
        return self.model.score.values().cpu().numpy()

    def advantage_matrix(self) -> NDArray[np.float64]:
        """``(S, A)``: ``A*_r̂ = r̂ + γ P V*_r̂ − V*_r̂`` (−regret per transition)."""
        with torch.no_grad():
            return self.model.score.advantage_table().cpu().numpy()

    def _config(self) -> dict[str, Any]:
        return {
            **super()._config(),
            **self._reward_config(),
            "gamma": self.gamma,
            "transition_format": self.transition_format,
            "init_std": self.init_std,
        }
