"""Learning from human preferences with the regret model (thesis: Hatgis-Kessell; Knox et al. 2022, 2023).

``rlhf`` works on plain arrays of any tabular MDP (see :class:`rlhf.types.TabularMDP`); it never
imports a concrete environment. The names below are the public API; everything else lives in the
submodules (``rlhf.planning``, ``rlhf.models``, ``rlhf.learners``, ...).
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

from rlhf.callbacks import PolicyEvaluationCallback, TrueRewardCallback, area_above_curve
from rlhf.datasets import PreferenceDataset
from rlhf.evaluation import PolicyEvaluator
from rlhf.labelers import PartialReturnLabeler, RegretLabeler, make_synthetic_dataset
from rlhf.learners import AdvantageLearner, ExactRegretLearner, PartialReturnLearner, RegretLearner
from rlhf.planning import (
    NonTerminatingPolicyError,
    greedy_policy,
    policy_evaluation,
    scaled_return,
    value_iteration,
)
from rlhf.policies import GreedyAdvantagePolicy, TabularPolicy
from rlhf.qlearning import QLearning
from rlhf.rollouts import (
    RolloutPreferences,
    RolloutSegments,
    collect_pairs,
    collect_trajectories,
    fragment,
    project_policy,
    projected_scaled_return,
)
from rlhf.segments import Segments, sample_pairs
from rlhf.successor_features import PolicySet, generate_policy_set
from rlhf.teachers import (
    DQNAdvantageOracle,
    PartialReturnTeacher,
    RegretTeacher,
    TabularAdvantageOracle,
    label_pairs,
    train_dqn_oracle,
)
from rlhf.types import TabularMDP, as_tabular_mdp
from rlhf.wrappers import LearnedRewardWrapper, shift_advantage

try:
    __version__ = version("regret-rlhf")
except PackageNotFoundError:  # a source checkout that was never installed
    __version__ = "0+unknown"

__all__ = [
    "AdvantageLearner",
    "DQNAdvantageOracle",
    "ExactRegretLearner",
    "GreedyAdvantagePolicy",
    "LearnedRewardWrapper",
    "NonTerminatingPolicyError",
    "PartialReturnLabeler",
    "PartialReturnLearner",
    "PartialReturnTeacher",
    "PolicyEvaluationCallback",
    "PolicyEvaluator",
    "PolicySet",
    "PreferenceDataset",
    "QLearning",
    "RegretLabeler",
    "RegretLearner",
    "RegretTeacher",
    "RolloutPreferences",
    "RolloutSegments",
    "Segments",
    "TabularAdvantageOracle",
    "TabularMDP",
    "TabularPolicy",
    "TrueRewardCallback",
    "__version__",
    "area_above_curve",
    "as_tabular_mdp",
    "collect_pairs",
    "collect_trajectories",
    "fragment",
    "generate_policy_set",
    "greedy_policy",
    "label_pairs",
    "make_synthetic_dataset",
    "policy_evaluation",
    "project_policy",
    "projected_scaled_return",
    "sample_pairs",
    "scaled_return",
    "shift_advantage",
    "train_dqn_oracle",
    "value_iteration",
]
