"""Score models and the preference model (thesis Eq. 1–8; SPEC §2–§4).

============================  ========================================================================
name                          what
============================  ========================================================================
:class:`SegmentBatch`         ``N`` segments as tensors (observations, actions, next, mask, features)
:class:`PairBatch`            labelled segment pairs
:class:`ScoreModel`           the interface: ``segment_scores(batch) -> (N,)``; ``score_table()``
:class:`TransitionScore`      scores of single transitions (partial-return form, Eq. 2)
:class:`TabularScore`         a free ``(S, A)`` table (r̂, or Â* under regret preferences)
:class:`LinearScore`          ``φᵀw`` over K transition features (a linear r̂)
:class:`MLPScore`             an MLP over observations, one output per discrete action
:class:`RegretScore`          ``g = Â_r̂ = r̂ + γPV̂ − V̂`` (Eq. 5): :class:`SuccessorFeatureRegret`
                              (Eq. 7, Algorithm 1) and :class:`ExactRegret` (V*_r̂, envelope theorem)
:class:`BoltzmannScale`       β, fixed or fitted
:class:`PreferenceModel`      ``logit = β · (score(σ1) − score(σ2))``
============================  ========================================================================
"""

from __future__ import annotations

from rlhf.models.base import ScoreModel, TransitionScore
from rlhf.models.batch import PairBatch, PreferenceData, SegmentBatch, signed_pair_index
from rlhf.models.mlp import MLPScore
from rlhf.models.preference import BoltzmannScale, PreferenceModel
from rlhf.models.regret import ExactRegret, RegretScore, SuccessorFeatureRegret
from rlhf.models.tabular import LinearScore, TabularScore, feature_difference, feature_sums

__all__ = [
    "BoltzmannScale",
    "ExactRegret",
    "LinearScore",
    "MLPScore",
    "PairBatch",
    "PreferenceData",
    "PreferenceModel",
    "RegretScore",
    "ScoreModel",
    "SegmentBatch",
    "SuccessorFeatureRegret",
    "TabularScore",
    "TransitionScore",
    "feature_difference",
    "feature_sums",
    "signed_pair_index",
]
