"""A neural score model: an MLP over observation vectors with one output head per discrete action."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch
from numpy.typing import ArrayLike
from torch import nn

from rlhf.models.base import TransitionScore
from rlhf.models.batch import SegmentBatch

if TYPE_CHECKING:
    from rlhf.models.neural import PackedPairs

__all__ = ["MLPScore"]


class MLPScore(TransitionScore):
    """``g(o, a) = f_θ(o)[a]``: an MLP of the observation with ``A`` outputs, one per action.

    It reads :attr:`SegmentBatch.observations` as ``(N, L, D)`` float vectors, so it works on any
    Gymnasium env with ``Box`` observations and ``Discrete`` actions; on a tabular MDP, give it each
    state's vector (``state_observations``) and it looks the batch's state indices up. The initial weights are drawn from ``generator`` only (PyTorch's default
    uniform ``±1/√fan_in`` ranges), never from torch's global generator.

    Args:
        observation_dim: ``D``.
        n_actions: ``A``.
        hidden_sizes: widths of the hidden layers.
        activation: the hidden layers' activation module class.
        state_observations: ``(S, D)`` the observation of every state of a tabular MDP, for batches of
            state indices and for :meth:`score_table` (e.g. to evaluate greedy Â* exactly).
        terminal_mask: ``(S,)`` absorbing states of that MDP (their rows of the table are 0).
        generator: seeds the initial weights.
        dtype: parameter dtype.
    """

    net: nn.Sequential
    state_observations: torch.Tensor | None
    state_mask: torch.Tensor | None

    def __init__(
        self,
        observation_dim: int,
        n_actions: int,
        hidden_sizes: Sequence[int] = (64, 64),
        activation: type[nn.Module] = nn.ReLU,
        state_observations: ArrayLike | None = None,
        terminal_mask: ArrayLike | None = None,
        generator: torch.Generator | None = None,
        dtype: torch.dtype = torch.float64,
    ) -> None:
        super().__init__()
        if observation_dim < 1 or n_actions < 1 or any(h < 1 for h in hidden_sizes):
            raise ValueError(
                f"MLPScore: expected positive sizes, got observation_dim={observation_dim}, "
                f"n_actions={n_actions}, hidden_sizes={tuple(hidden_sizes)}"
            )
        sizes = [int(observation_dim), *map(int, hidden_sizes), int(n_actions)]
        layers: list[nn.Module] = []
        for i, (fan_in, fan_out) in enumerate(itertools.pairwise(sizes)):
            layers.append(nn.Linear(fan_in, fan_out, dtype=dtype, device="meta"))
            if i < len(sizes) - 2:
                layers.append(activation())
        self.net = nn.Sequential(*layers).to_empty(device="cpu")
        gen = generator if generator is not None else torch.Generator().manual_seed(0)
        for layer in self.net:
            if isinstance(layer, nn.Linear):
                bound = 1.0 / math.sqrt(layer.in_features)
                nn.init.uniform_(layer.weight, -bound, bound, generator=gen)
                nn.init.uniform_(layer.bias, -bound, bound, generator=gen)
        self._n_actions = int(n_actions)
        self._dtype = dtype
        obs = None
        mask = None
        if state_observations is not None:
            obs = torch.as_tensor(np.asarray(state_observations), dtype=dtype)
            if obs.ndim != 2 or obs.shape[1] != observation_dim:
                raise ValueError(
                    f"state_observations: expected (S, {observation_dim}), got {tuple(obs.shape)}"
                )
            term = (
                np.zeros(obs.shape[0], dtype=bool)
                if terminal_mask is None
                else np.asarray(terminal_mask, bool)
            )
            if term.shape != (obs.shape[0],):
                raise ValueError(f"terminal_mask: expected ({obs.shape[0]},), got {term.shape}")
            mask = torch.as_tensor(~term, dtype=dtype)
        self.register_buffer("state_observations", obs, persistent=False)
        self.register_buffer("state_mask", mask, persistent=False)

    @property
    def n_actions(self) -> int:
        return self._n_actions

    def action_scores(self, observations: torch.Tensor) -> torch.Tensor:
        """``(..., A)``: ``g(o, a)`` of every action for observations ``(..., D)``."""
        out: torch.Tensor = self.net(observations)
        return out

    def transition_scores(self, batch: SegmentBatch) -> torch.Tensor:
        obs = batch.observations
        if obs.ndim == 2:  # state indices of a tabular MDP: look up their observation vectors
            if self.state_observations is None:
                raise ValueError(
                    "MLPScore: the batch holds state indices; build the model with state_observations (S, D)"
                )
            obs = self.state_observations[obs]
        out = self.action_scores(obs.to(self._dtype))
        return out.gather(-1, batch.actions[..., None])[..., 0].to(torch.float64)

    def packed_member_differences(self, pairs: PackedPairs) -> tuple[torch.Tensor, torch.Tensor]:
        """``((1, N), 0)``: the score differences of :class:`~rlhf.models.neural.PackedPairs`, the
        network run once on both segments' observations (no extra loss term)."""
        out = self.action_scores(pairs.observations.to(self._dtype))  # (N, 2, L, A)
        g = out.gather(-1, pairs.actions[..., None])[..., 0].to(torch.float64)
        diff = (g * pairs.signed_mask).sum(dim=(1, 2))[None]
        return diff, torch.zeros((), dtype=torch.float64, device=diff.device)

    def flat_score_table(self) -> torch.Tensor:
        if self.state_observations is None or self.state_mask is None:
            raise NotImplementedError("MLPScore: built without state_observations, so no (S, A) table")
        table = self.action_scores(self.state_observations) * self.state_mask[:, None]
        return table.to(torch.float64).reshape(-1)
