"""The preference model: two segment scores → one logit, with a Boltzmann scale (thesis Eq. 1, 8).

``logit = β · (score(σ1) − score(σ2))`` is the log-odds of ``σ1 ≻ σ2``; it is antisymmetric by
construction, so "augmenting" a dataset with swapped pairs changes nothing.
"""

from __future__ import annotations

import math
from typing import Generic, TypeVar

import torch
from torch import nn

from rlhf.models.base import ScoreModel
from rlhf.models.batch import PairBatch

__all__ = ["BoltzmannScale", "PreferenceModel"]

ScoreT = TypeVar("ScoreT", bound=ScoreModel)


class BoltzmannScale(nn.Module):
    """The Boltzmann scale (inverse temperature) β > 0, fixed or fitted (``β = exp(log β)``)."""

    log_beta: torch.Tensor

    def __init__(self, beta: float = 1.0, fit: bool = False) -> None:
        super().__init__()
        if not (beta > 0 and math.isfinite(beta)):
            raise ValueError(f"beta: expected a positive finite number, got {beta}")
        log_beta = torch.tensor(math.log(beta), dtype=torch.float64)
        self.fit = fit
        if fit:
            self.log_beta = nn.Parameter(log_beta)
        else:
            self.register_buffer("log_beta", log_beta)

    def forward(self) -> torch.Tensor:
        return torch.exp(self.log_beta)


class PreferenceModel(nn.Module, Generic[ScoreT]):
    """A score model and a :class:`BoltzmannScale`: ``P(σ1 ≻ σ2) = logistic(β · Δscore)`` (Eq. 8)."""

    score: ScoreT
    scale: BoltzmannScale

    def __init__(self, score: ScoreT, scale: BoltzmannScale | None = None) -> None:
        super().__init__()
        self.score = score
        self.scale = BoltzmannScale() if scale is None else scale

    def logits(self, pairs: PairBatch) -> torch.Tensor:
        """``(N,)``: ``β · (score(first) − score(second))``, the log-odds of ``first ≻ second``."""
        logits: torch.Tensor = self.scale() * self.score.score_difference(pairs)
        return logits

    def forward(self, pairs: PairBatch) -> torch.Tensor:
        return self.logits(pairs)
