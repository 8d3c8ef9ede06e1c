"""Learners of r̂ and Â* from preferences (thesis §4–§7, Eq. 1–8, Algorithm 1; SPEC §2–§4).

==========================  ==================================================  ===========================
learner                     score model                                         behaviour
==========================  ==================================================  ===========================
:class:`PartialReturnLearner`  r̂ linear in the features or tabular (Eq. 2)       ``policy()``: planning on r̂
:class:`AdvantageLearner`      a free table under the partial-return form → Â*   ``greedy_policy()``: greedy Â*
:class:`RegretLearner`         ``Â_r̂`` with Ṽ* over a policy set (Eq. 7)         ``policy()``: planning on r̂
:class:`ExactRegretLearner`    ``Â_r̂`` with V*_r̂ re-planned exactly              ``policy()``: planning on r̂
==========================  ==================================================  ===========================

Every learner has Stable-Baselines3's shape (:mod:`rlhf.learners.base`): ``learn(dataset) -> self``,
callbacks, an SB3 ``Logger``, ``save``/``load``, ``device="auto"``, an explicit ``seed``.
"""

from __future__ import annotations

from rlhf.learners.advantage import AdvantageLearner
from rlhf.learners.base import PreferenceLearner, TrainingDefaults, resolve_device
from rlhf.learners.exact_regret import ExactRegretLearner
from rlhf.learners.partial_return import PartialReturnLearner
from rlhf.learners.regret import RegretLearner
from rlhf.learners.reward import RewardLearner

__all__ = [
    "AdvantageLearner",
    "ExactRegretLearner",
    "PartialReturnLearner",
    "PreferenceLearner",
    "RegretLearner",
    "RewardLearner",
    "TrainingDefaults",
    "resolve_device",
]
