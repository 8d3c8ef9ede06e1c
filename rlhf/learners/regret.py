"""Learning r̂ with the regret preference model via successor features (thesis Algorithm 1, Eq. 5–7)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from rlhf.arrays import compact_transition
from rlhf.learners.base import Features, TrainingDefaults
from rlhf.learners.reward import RewardLearner
from rlhf.models import LinearScore, ScoreModel, SuccessorFeatureRegret, TabularScore
from rlhf.models.regret import TransitionFormat
from rlhf.planning import DEFAULT_GAMMA
from rlhf.successor_features import PolicySet, generate_policy_set
from rlhf.types import MDPArrays, TabularMDP

__all__ = ["POLICY_SET_FOLDER", "RegretLearner"]

POLICY_SET_FOLDER = "policy_set"


class RegretLearner(RewardLearner[SuccessorFeatureRegret]):
    """Learns r̂ under the regret model with ``V̂ = Ṽ*`` over a policy set Π (Algorithm 1, Eq. 7).

    ``g(σ, t) = Â_r̂(s_t, a_t) = r̂(s_t, a_t) + γ Σ_s' P(s'|s_t, a_t) Ṽ*(s') − Ṽ*(s_t)`` with
    ``Ṽ*(s)`` the softmax (temperature ``temperature``) over π ∈ Π of ``V^π(s) = ψ_V^π(s)·w``; ψ is
    computed once, exactly (:class:`~rlhf.models.SuccessorFeatureRegret`). ``policy_set=None``
    generates Π as in the reference (:func:`rlhf.successor_features.generate_policy_set`, which needs
    the MDP's ``reward_weights`` to exclude the true optimal policy). With ``features="tabular"`` the
    successor representation ``M_π = (I − γ P_π)^{-1}`` is used (the same numbers as one-hot successor
    features). For ``V̂ = V*_r̂`` exactly, see :class:`~rlhf.learners.ExactRegretLearner`.

    Defaults: full-batch Adam, learning rate 0.5 with a 50-step linear warm-up, 500 steps, best-loss
    selection. (Successor features of looping policies are of order 1/(1 − γ), so full-size first
    steps can throw V̂ far off; the warm-up avoids that.)

    Args:
        mdp: any :class:`~rlhf.types.TabularMDP`.
        features: r̂ linear in the MDP's K features (``"reward"``) or a free table (``"tabular"``).
        policy_set: Π; ``None`` generates one with the learner's seed.
        n_policies: size of a generated Π.
        temperature: T of the softmax in Eq. 7 (0.001 as in the reference; 0 is a hard max).
        gamma: discount of V̂, Q̂ (0.999 as in the reference).
        transition_format: the torch ``P``: ``"auto"``, ``"dense"`` or ``"sparse"``.
        model: a :class:`~rlhf.models.SuccessorFeatureRegret` to fit instead (the arguments above are
            then ignored).
        init_std: standard deviation of random initial parameters (seeded); 0 = zeros.
        init_params: initial ``w (K,)`` or table ``(S, A)``.
        **kwargs: see :class:`~rlhf.learners.base.PreferenceLearner`.
    """

    def __init__(
        self,
        mdp: TabularMDP | MDPArrays,
        *,
        features: Features = "reward",
        policy_set: PolicySet | None = None,
        n_policies: int = 100,
        temperature: float = 0.001,
        gamma: float = DEFAULT_GAMMA,
        transition_format: TransitionFormat = "auto",
        model: SuccessorFeatureRegret | None = None,
        init_std: float = 0.0,
        init_params: NDArray[np.float64] | None = None,
        **kwargs: Any,
    ) -> None:
        if not (0.0 <= gamma <= 1.0):
            raise ValueError(f"gamma: expected a discount in [0, 1], got {gamma}")
        if temperature < 0 or not math.isfinite(temperature):
            raise ValueError(f"temperature: expected >= 0, got {temperature}")
        super().__init__(mdp, **kwargs)
        self.n_policies = int(n_policies)
        self.init_std = float(init_std)
        self.transition_format: TransitionFormat = transition_format
        if model is None:
            reward = self._build_reward_score(features, init_params, init_std)
            if policy_set is None:
                policy_set = self._generate_policy_set(gamma)
            model = SuccessorFeatureRegret(
                reward, self.arrays, policy_set, gamma, temperature, transition_format
            )
        self._set_model(model)

    def _generate_policy_set(self, gamma: float) -> PolicySet:
        a = self.arrays
        if a.reward_weights is None:
            raise ValueError(
                "policy_set: the MDP has no reward_weights to exclude the true optimal policy from a generated "
                "policy set; pass policy_set=generate_policy_set(...) explicitly"
            )
        return generate_policy_set(
            compact_transition(a.transition, a.n_states, a.n_actions),
            a.expected_features,
            a.terminal_mask,
            a.reward_weights,
            self.np_rng,
            n_policies=self.n_policies,
            gamma=gamma,
        )

    @classmethod
    def training_defaults(cls, score: ScoreModel | None = None) -> TrainingDefaults:
        return TrainingDefaults(learning_rate=0.5, n_steps=500, warmup_steps=50)

    # ------------------------------------------------------------------ the model's parts
    @property
    def gamma(self) -> float:
        return self.model.score.gamma

    @property
    def temperature(self) -> float:
        return self.model.score.temperature

    @property
    def planning_gamma(self) -> float:
        return self.gamma

    @property
    def reward_score(self) -> LinearScore | TabularScore:
        return self.model.score.reward

    @property
    def policy_set(self) -> PolicySet:
        """Π."""
        return self.model.score.policy_set

    def set_policy_set(self, policy_set: PolicySet) -> None:
        """Use Π = ``policy_set`` (its successor features are computed once, now)."""
        self.model.score.set_policy_set(policy_set)

    def values(self) -> NDArray[np.float64]:
        """``(S,)``: the model's Ṽ* under the current parameters."""
        return self.model.score.values().cpu().numpy()

    def advantage_matrix(self) -> NDArray[np.float64]:
        """``(S, A)``: ``Â_r̂ = r̂ + γ P Ṽ* − Ṽ*`` under the current parameters (−regret per transition)."""
        with torch.no_grad():
            return self.model.score.advantage_table().cpu().numpy()

    # ------------------------------------------------------------------ persistence
    def _config(self) -> dict[str, Any]:
        return {
            **super()._config(),
            **self._reward_config(),
            "gamma": self.gamma,
            "temperature": self.temperature,
            "n_policies": self.n_policies,
            "transition_format": self.transition_format,
            "init_std": self.init_std,
        }

    def _write_parts(self, folder: Path) -> None:
        (folder / POLICY_SET_FOLDER).mkdir()
        self.policy_set.write(folder / POLICY_SET_FOLDER)

    @classmethod
    def _from_config(
        cls, mdp: TabularMDP | MDPArrays, params: dict[str, Any], path: Path, device: str | torch.device
    ) -> RegretLearner:
        if "features" not in params:
            raise ValueError(f"{path}: saved with a custom score model; rebuild it and load its state_dict")
        policy_set = PolicySet.load(path / POLICY_SET_FOLDER)
        return cls(mdp, device=device, policy_set=policy_set, **params)
