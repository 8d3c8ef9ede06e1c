"""The score-model interface every learner trains (thesis Eq. 8; SPEC §2).

A preference model scores each transition of a segment with ``g``, sums over the segment and compares
two segments: ``P(σ1 ≻ σ2) = logistic(β · (Σ_t g(σ1, t) − Σ_t g(σ2, t)))``. A :class:`ScoreModel` is
the ``g`` part: a ``torch.nn.Module`` that turns a :class:`~rlhf.models.batch.SegmentBatch` into one
score per segment. Partial return uses ``g = r̂`` (Eq. 2), regret ``g = Â_r̂`` (Eq. 5–6), and learning
Â* uses the partial-return form with a free ``g`` (SPEC §4).

Models whose ``g`` can be evaluated at every ``(s, a)`` of a tabular MDP offer :meth:`ScoreModel.score_table`;
regret models also offer ``reward_table()`` (r̂) and ``advantage_table()`` (Â_r̂).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar

import torch
from torch import nn

from rlhf.models.batch import PairBatch, SegmentBatch

__all__ = ["ScoreModel", "TransitionScore"]


class ScoreModel(nn.Module, ABC):
    """A segment score ``Σ_t g(σ, t)`` (Eq. 8); transitions from the absorbing state contribute 0."""

    uses_features: ClassVar[bool] = False
    """Whether the model reads :attr:`SegmentBatch.features` (learners then build them)."""

    @abstractmethod
    def segment_scores(self, batch: SegmentBatch) -> torch.Tensor:
        """``(N,)``: ``Σ_t g(s_t, a_t, s_{t+1})`` over each segment's real (unmasked) transitions."""

    def score_difference(self, pairs: PairBatch) -> torch.Tensor:
        """``(N,)``: ``score(first) − score(second)``, the quantity the logit scales (antisymmetric)."""
        return self.segment_scores(pairs.first) - self.segment_scores(pairs.second)

    def flat_score_table(self) -> torch.Tensor:
        """``(S·A,)``: ``g(s, a)`` for every state-action of a tabular MDP (row ``s·A + a``), 0 on
        absorbing states, where the model can be evaluated there.

        Raises:
            NotImplementedError: for a model without a tabular reading.
        """
        raise NotImplementedError(f"{type(self).__name__} has no (S, A) score table")

    def score_table(self) -> torch.Tensor:
        """``(S, A)``: :meth:`flat_score_table` as a table."""
        flat = self.flat_score_table()
        return flat.reshape(-1, self.n_actions)

    @property
    def n_actions(self) -> int:
        """``A``."""
        raise NotImplementedError(f"{type(self).__name__} does not know its number of actions")


class TransitionScore(ScoreModel):
    """A score that is a function of one transition, ``g(s, a, s')``: the partial-return form (Eq. 2).

    Read as a reward it is r̂; fitted to regret preferences it learns Â* (SPEC §4).
    """

    @abstractmethod
    def transition_scores(self, batch: SegmentBatch) -> torch.Tensor:
        """``(N, L)``: ``g`` of every transition (absorbing ones included; the mask zeroes them)."""

    def segment_scores(self, batch: SegmentBatch) -> torch.Tensor:
        return (self.transition_scores(batch) * batch.mask).sum(dim=1)
