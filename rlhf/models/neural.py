"""Neural score models over observation vectors (issue 10; thesis Eq. 2, 3, 5, 8; SPEC §2–§4).

* :class:`ActionHeads` — the interface of a model with one output per discrete action,
  ``action_scores(o) -> (..., A)``: :class:`~rlhf.models.MLPScore` (``g(o, a)``: r̂ under partial
  return, Â* under regret preferences) and :class:`BellmanRegretScore` (its r̂).
* :class:`BellmanRegretScore` — the regret model of r̂ **without a transition matrix**: r̂ and a
  Q-network are learned together; ``Ṽ*(s) = max_a Q(s, a)`` and ``Q`` is held to the Bellman
  equation of r̂ on the observed transitions (a penalty), so the per-transition score
  ``r̂(s, a) + γ Ṽ*(s') − Ṽ*(s)`` approximates ``A*_r̂(s, a)`` (Eq. 5; docs/models.md, "Neural regret").
* :class:`ScoreEnsemble` — ``k`` members (each trained on its own loss), mean and spread.

Models that add a term to the training loss meet :class:`PenalisedScore`; ensembles
:class:`MemberScores`.

Training reads :class:`PackedPairs`: a pair's two segments side by side in contiguous tensors, so a
minibatch is a handful of row gathers and each network runs once per step on both segments
(:class:`PackedScores`: ``packed_member_differences``, met by all three models here).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch
from torch import nn

from rlhf.models.base import ScoreModel
from rlhf.models.batch import PairBatch, SegmentBatch
from rlhf.models.mlp import MLPScore
from rlhf.models.rollout_batch import RolloutBatch

__all__ = [
    "ActionHeads",
    "BellmanRegretScore",
    "MemberScores",
    "PackedPairs",
    "PackedScores",
    "PenalisedScore",
    "ScoreEnsemble",
    "member_differences",
]


@runtime_checkable
class ActionHeads(Protocol):
    """A model with one score per discrete action of an observation vector."""

    def action_scores(self, observations: torch.Tensor) -> torch.Tensor:
        """``(..., A)`` for observations ``(..., D)``."""
        ...


@runtime_checkable
class PenalisedScore(Protocol):
    """A score whose training loss has an extra term (e.g. a consistency penalty)."""

    def difference_and_penalty(self, pairs: PairBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """``(score(first) − score(second) (N,), penalty ())``."""
        ...


@runtime_checkable
class MemberScores(Protocol):
    """An ensemble: every member's score difference (each member has its own loss)."""

    def member_differences(self, pairs: PairBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """``(differences (k, N), summed penalty ())``."""
        ...


@dataclass(frozen=True, eq=False)
class PackedPairs:
    """``N`` labelled rollout pairs, the two segments of a pair side by side (index 0 the first, 1
    the second), contiguous, for minibatches by :meth:`rows`. Built once by :meth:`from_pairs`."""

    observations: torch.Tensor
    """``(N, 2, L, D)``: o_0 … o_{L−1} of both segments."""
    final_observations: torch.Tensor
    """``(N, 2, D)``: o_L."""
    actions: torch.Tensor
    """``(N, 2, L)`` int64."""
    mask: torch.Tensor
    """``(N, 2, L)`` float64: 0 for transitions from the absorbing state."""
    signed_mask: torch.Tensor
    """``(N, 2, L)`` float64: ``mask`` for the first segment, ``−mask`` for the second (a score
    difference is ``Σ g · signed_mask``)."""
    alive: torch.Tensor
    """``(N, 2, L)`` in the observations' dtype: 0 where the transition entered a terminal state."""
    labels: torch.Tensor
    """``(N,)`` float64."""

    def __len__(self) -> int:
        return int(self.labels.shape[0])

    def rows(self, index: torch.Tensor) -> PackedPairs:
        """The pairs ``index`` (an int64 index tensor), unchecked (the fields are consistent by construction)."""
        return PackedPairs(*(t.index_select(0, index) for t in self._fields()))

    def _fields(self) -> tuple[torch.Tensor, ...]:
        return (
            self.observations,
            self.final_observations,
            self.actions,
            self.mask,
            self.signed_mask,
            self.alive,
            self.labels,
        )

    @classmethod
    def from_pairs(cls, pairs: PairBatch) -> PackedPairs:
        """Pack a :class:`PairBatch` of :class:`~rlhf.models.rollout_batch.RolloutBatch` segments.

        Raises:
            ValueError: segments that are not rollout batches of one length.
        """
        first, second = pairs.first, pairs.second
        if not (isinstance(first, RolloutBatch) and isinstance(second, RolloutBatch)) or (
            first.observations.shape != second.observations.shape
        ):
            raise ValueError("PackedPairs: expected RolloutBatch segments of the same shape")
        obs = torch.stack([first.observations, second.observations], dim=1).contiguous()
        final = torch.stack([first.next_observations[:, -1], second.next_observations[:, -1]], dim=1)
        mask = torch.stack([first.mask, second.mask], dim=1).to(torch.float64)
        sign = torch.tensor([1.0, -1.0], dtype=torch.float64, device=mask.device).view(1, 2, 1)
        terminated = [
            torch.zeros_like(b.mask) if b.terminated is None else b.terminated for b in (first, second)
        ]
        return cls(
            obs,
            final.contiguous(),
            torch.stack([first.actions, second.actions], dim=1).contiguous(),
            mask.contiguous(),
            (mask * sign).contiguous(),
            (1.0 - torch.stack(terminated, dim=1)).to(obs.dtype).contiguous(),
            pairs.labels.to(torch.float64),
        )


@runtime_checkable
class PackedScores(Protocol):
    """A model (or ensemble) that scores :class:`PackedPairs` directly."""

    def packed_member_differences(self, pairs: PackedPairs) -> tuple[torch.Tensor, torch.Tensor]:
        """``(k, N)`` float64 score differences ``score(first) − score(second)`` (``k = 1`` for a
        single model) and the summed extra loss term ``()``."""
        ...


def packed_transition_differences(g: torch.Tensor, pairs: PackedPairs) -> torch.Tensor:
    """``(1, N)``: ``Σ_t g(first, t) − Σ_t g(second, t)`` of per-transition scores ``g (N, 2, L)``
    (in float64; absorbing transitions masked)."""
    return (g.to(torch.float64) * pairs.signed_mask).sum(dim=(1, 2))[None]


def member_differences(score: ScoreModel, pairs: PairBatch) -> tuple[torch.Tensor, torch.Tensor]:
    """``(k, N)`` score differences and the penalty of any score model (``k = 1`` for a single one)."""
    if isinstance(score, MemberScores):
        return score.member_differences(pairs)
    if isinstance(score, PenalisedScore):
        diff, penalty = score.difference_and_penalty(pairs)
        return diff[None], penalty
    diff = score.score_difference(pairs)
    return diff[None], torch.zeros((), dtype=diff.dtype, device=diff.device)


class BellmanRegretScore(ScoreModel):
    """The regret model of a neural r̂ whose Ṽ* comes from a Bellman-consistent Q-network.

    Per transition ``g(s, a, s') = r̂(s, a) + γ (1 − done) Ṽ(s') − Ṽ(s)`` with
    ``Ṽ(s) = max_a Q(s, a)`` (or ``τ log Σ_a exp(Q(s, a)/τ)`` for ``temperature`` τ > 0, the
    low-temperature softmax of Eq. 7), so a segment's score is ``−regret_d(σ)`` of Eq. 3 with Ṽ* in
    place of V*_r̂. The training loss adds ``consistency_weight`` times the mean squared Bellman
    residual ``(Q(s, a) − r̂(s, a) − γ (1 − done) Ṽ(s'))²`` over the batch's real transitions: on the
    observed transitions of a deterministic env, a zero residual makes ``Q = Q*_r̂`` there and
    ``Ṽ = V*_r̂`` (Q elsewhere is the network's extrapolation). Transitions from the absorbing state
    score 0.

    Args:
        observation_dim: ``D``.
        n_actions: ``A``.
        hidden_sizes: hidden widths of both networks.
        gamma: the discount of Ṽ and of the Bellman residual (0 < γ ≤ 1).
        temperature: τ ≥ 0 of the soft maximum (0 = hard max).
        consistency_weight: weight of the Bellman penalty (> 0).
        generator: seeds both networks' initial weights.
        dtype: parameter dtype.
    """

    def __init__(
        self,
        observation_dim: int,
        n_actions: int,
        hidden_sizes: Sequence[int] = (64, 64),
        *,
        gamma: float = 0.99,
        temperature: float = 0.0,
        consistency_weight: float = 1.0,
        generator: torch.Generator | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        super().__init__()
        if not 0 < gamma <= 1:
            raise ValueError(f"gamma: expected 0 < gamma <= 1, got {gamma}")
        if not (temperature >= 0 and math.isfinite(temperature)):
            raise ValueError(f"temperature: expected a finite number >= 0, got {temperature}")
        if not (consistency_weight > 0 and math.isfinite(consistency_weight)):
            raise ValueError(f"consistency_weight: expected a positive number, got {consistency_weight}")
        gen = generator if generator is not None else torch.Generator().manual_seed(0)
        self.reward = MLPScore(observation_dim, n_actions, hidden_sizes, generator=gen, dtype=dtype)
        self.q = MLPScore(observation_dim, n_actions, hidden_sizes, generator=gen, dtype=dtype)
        self.gamma, self.temperature = float(gamma), float(temperature)
        self.consistency_weight = float(consistency_weight)
        self._n_actions = int(n_actions)

    @property
    def n_actions(self) -> int:
        return self._n_actions

    def action_scores(self, observations: torch.Tensor) -> torch.Tensor:
        """``(..., A)``: r̂(o, ·) (the reward the model learns)."""
        return self.reward.action_scores(observations)

    def q_values(self, observations: torch.Tensor) -> torch.Tensor:
        """``(..., A)``: Q(o, ·), the approximation of ``Q*_r̂``."""
        return self.q.action_scores(observations)

    def values(self, observations: torch.Tensor) -> torch.Tensor:
        """``(...)``: Ṽ(o) = max_a Q(o, a) (soft maximum when τ > 0)."""
        return self._soft_max(self.q_values(observations))

    def _soft_max(self, q: torch.Tensor) -> torch.Tensor:
        if self.temperature == 0:
            return q.max(dim=-1).values
        return self.temperature * torch.logsumexp(q / self.temperature, dim=-1)

    def _terms(self, batch: SegmentBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """``(g (N, L), squared Bellman residual (N, L))``, unmasked."""
        if not isinstance(batch, RolloutBatch) or batch.terminated is None:
            raise ValueError(
                "BellmanRegretScore: needs a RolloutBatch with terminations (rlhf.models.rollout_batch)"
            )
        obs = batch.all_observations()  # (N, L+1, D): each observation through each network once
        r_all = self.reward.action_scores(obs[:, :-1])
        q_all = self.q.action_scores(obs)
        v_all = self._soft_max(q_all)
        a = batch.actions[..., None]
        r = r_all.gather(-1, a)[..., 0]
        q = q_all[:, :-1].gather(-1, a)[..., 0]
        alive = 1.0 - batch.terminated.to(r.dtype)
        target = r + self.gamma * alive * v_all[:, 1:]
        g = target - v_all[:, :-1]
        return g.to(torch.float64), ((q - target) ** 2).to(torch.float64)

    def transition_scores(self, batch: SegmentBatch) -> torch.Tensor:
        """``(N, L)``: ``r̂ + γ (1 − done) Ṽ(s') − Ṽ(s)`` (absorbing ones included; the mask zeroes them)."""
        return self._terms(batch)[0]

    def segment_scores(self, batch: SegmentBatch) -> torch.Tensor:
        return (self.transition_scores(batch) * batch.mask).sum(dim=1)

    def difference_and_penalty(self, pairs: PairBatch) -> tuple[torch.Tensor, torch.Tensor]:
        g1, res1 = self._terms(pairs.first)
        g2, res2 = self._terms(pairs.second)
        m1, m2 = pairs.first.mask, pairs.second.mask
        diff = (g1 * m1).sum(dim=1) - (g2 * m2).sum(dim=1)
        count = (m1.sum() + m2.sum()).clamp(min=1.0)
        penalty = self.consistency_weight * ((res1 * m1).sum() + (res2 * m2).sum()) / count
        return diff, penalty

    def packed_member_differences(self, pairs: PackedPairs) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`difference_and_penalty` on :class:`PackedPairs`: each network runs once on both segments."""
        obs, a = pairs.observations, pairs.actions[..., None]
        r = self.reward.action_scores(obs).gather(-1, a)[..., 0]  # (N, 2, L)
        q_all = self.q_values(torch.cat([obs, pairs.final_observations[:, :, None]], dim=2))
        v_all = self._soft_max(q_all)  # (N, 2, L + 1)
        q = q_all[:, :, :-1].gather(-1, a)[..., 0]
        target = r + self.gamma * pairs.alive * v_all[..., 1:]
        diff = packed_transition_differences(target - v_all[..., :-1], pairs)
        residual = ((q - target) ** 2).to(torch.float64) * pairs.mask
        penalty = self.consistency_weight * residual.sum() / pairs.mask.sum().clamp(min=1.0)
        return diff, penalty


class ScoreEnsemble(ScoreModel):
    """``k`` score models of one kind; the score is the members' mean, each member fitted on its own loss.

    Args:
        members: at least one :class:`~rlhf.models.ScoreModel` (all with the same ``n_actions``).
    """

    def __init__(self, members: Sequence[ScoreModel]) -> None:
        super().__init__()
        if not members:
            raise ValueError("ScoreEnsemble: expected at least one member")
        if len({m.n_actions for m in members}) != 1:
            raise ValueError("ScoreEnsemble: members must have the same number of actions")
        self.members = nn.ModuleList(members)

    def __len__(self) -> int:
        return len(self.members)

    @property
    def n_actions(self) -> int:
        first: ScoreModel = self.members[0]  # type: ignore[assignment]
        return first.n_actions

    def _each(self) -> list[ScoreModel]:
        return [m for m in self.members if isinstance(m, ScoreModel)]

    def segment_scores(self, batch: SegmentBatch) -> torch.Tensor:
        return torch.stack([m.segment_scores(batch) for m in self._each()]).mean(dim=0)

    def member_differences(self, pairs: PairBatch) -> tuple[torch.Tensor, torch.Tensor]:
        diffs, penalties = zip(*(member_differences(m, pairs) for m in self._each()))
        return torch.cat(diffs), torch.stack(list(penalties)).sum()

    def packed_member_differences(self, pairs: PackedPairs) -> tuple[torch.Tensor, torch.Tensor]:
        """``(k, N)`` and the summed penalty (every member must be :class:`PackedScores`)."""
        diffs, penalties = [], []
        for m in self._each():
            if not isinstance(m, PackedScores):
                raise TypeError(f"ScoreEnsemble: {type(m).__name__} does not score PackedPairs")
            d, p = m.packed_member_differences(pairs)
            diffs.append(d)
            penalties.append(p)
        return torch.cat(diffs), torch.stack(penalties).sum()

    def member_action_scores(self, observations: torch.Tensor) -> torch.Tensor:
        """``(k, ..., A)``: every member's action scores (members must be :class:`ActionHeads`)."""
        out = []
        for m in self._each():
            if not isinstance(m, ActionHeads):
                raise TypeError(f"ScoreEnsemble: {type(m).__name__} has no action_scores")
            out.append(m.action_scores(observations))
        return torch.stack(out)

    def action_scores(self, observations: torch.Tensor) -> torch.Tensor:
        """``(..., A)``: the members' mean."""
        return self.member_action_scores(observations).mean(dim=0)
