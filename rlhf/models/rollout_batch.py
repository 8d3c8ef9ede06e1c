"""Rollout segments as tensors for the neural score models (issue 10).

:class:`ObservationEncoder` turns an env's observations into float vectors (a ``Box`` flattened, a
``Discrete`` one-hot); :class:`RolloutBatch` is a :class:`~rlhf.models.batch.SegmentBatch` of such
vectors that also carries which transitions entered a terminal state (the neural regret model needs it
to set ``V(s') = 0`` there); :func:`rollout_pairs` builds the labelled :class:`~rlhf.models.PairBatch`
of a :class:`~rlhf.rollouts.RolloutPreferences`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from numpy.typing import NDArray

from rlhf.models.batch import PairBatch, SegmentBatch
from rlhf.rollouts import RolloutPreferences, RolloutSegments

__all__ = ["ObservationEncoder", "RolloutBatch", "rollout_pairs"]


@dataclass(frozen=True)
class ObservationEncoder:
    """Observations of one space → float32 vectors ``(..., dim)``.

    ``kind="box"``: a ``Box`` of any shape, flattened; ``kind="discrete"``: a ``Discrete(n)`` index,
    one-hot of length ``n``.
    """

    kind: str
    shape: tuple[int, ...]
    """The observation shape (``()`` for ``Discrete``)."""
    raw_dim: int
    """Length of the flattened (or one-hot) observation."""
    fourier: int = 0
    """``F`` > 0 appends ``sin(π k x), cos(π k x)`` for ``k = 1 … F`` of every ``Box`` entry ``x``
    (fixed Fourier features: lets a small MLP resolve sharp structure of low-dimensional inputs such
    as grid coordinates)."""

    def __post_init__(self) -> None:
        if self.kind not in ("box", "discrete") or self.raw_dim < 1 or self.fourier < 0:
            raise ValueError(
                f"ObservationEncoder: bad kind {self.kind!r}, dim {self.raw_dim} or fourier {self.fourier}"
            )
        if self.fourier and self.kind != "box":
            raise ValueError("ObservationEncoder: Fourier features are for Box observations")

    @property
    def dim(self) -> int:
        """Length of the encoded vector."""
        return self.raw_dim * (1 + 2 * self.fourier)

    @classmethod
    def from_space(cls, space: gym.Space[Any], fourier: int = 0) -> ObservationEncoder:
        """The encoder of ``space``.

        Raises:
            ValueError: a space other than a non-empty ``Box`` or ``Discrete`` (one line, with what works).
        """
        if isinstance(space, gym.spaces.Discrete):
            return cls("discrete", (), int(space.n))
        if isinstance(space, gym.spaces.Box) and space.shape and int(np.prod(space.shape)) > 0:
            return cls("box", tuple(int(d) for d in space.shape), int(np.prod(space.shape)), int(fourier))
        raise ValueError(
            f"observation space {space}: the neural models take a Box (flattened) or a Discrete (one-hot) "
            "observation space; flatten others first (e.g. gymnasium.wrappers.FlattenObservation)"
        )

    def encode(self, observations: Any) -> NDArray[np.float32]:
        """``(*batch, dim)`` float32 vectors for observations ``(*batch, *shape)``.

        Raises:
            ValueError: observations of another shape, or a ``Discrete`` index out of range.
        """
        obs = np.asarray(observations)
        n_shape = len(self.shape)
        if n_shape and tuple(obs.shape[obs.ndim - n_shape :]) != self.shape:
            raise ValueError(f"observations: expected shape (..., {self.shape}), got {obs.shape}")
        if self.kind == "box":
            flat = obs.reshape(*obs.shape[: obs.ndim - n_shape], self.raw_dim).astype(np.float32)
            if not self.fourier:
                return flat
            angles = np.pi * flat[..., None] * np.arange(1, self.fourier + 1, dtype=np.float32)
            parts = [
                flat,
                np.sin(angles).reshape(*flat.shape[:-1], -1),
                np.cos(angles).reshape(*flat.shape[:-1], -1),
            ]
            return np.concatenate(parts, axis=-1).astype(np.float32)
        idx = obs.astype(np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= self.raw_dim or not np.array_equal(idx, obs)):
            raise ValueError(f"observations: expected Discrete indices in 0..{self.raw_dim - 1}")
        out = np.zeros((*idx.shape, self.raw_dim), dtype=np.float32)
        np.put_along_axis(out, idx[..., None], 1.0, axis=-1)
        return out

    def tensor(self, observations: Any, device: torch.device | str = "cpu") -> torch.Tensor:
        """:meth:`encode` as a float32 tensor on ``device``."""
        return torch.from_numpy(self.encode(observations)).to(device)


@dataclass(frozen=True, eq=False)
class RolloutBatch(SegmentBatch):
    """A :class:`SegmentBatch` of observation vectors ``(N, L, D)`` and their terminations."""

    terminated: torch.Tensor | None = None
    """``(N, L)`` float64: 1 where the transition entered a terminal state (its ``V(s')`` is 0)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.observations.ndim != 3:
            raise ValueError(
                f"RolloutBatch: observations must be (N, L, D), got {tuple(self.observations.shape)}"
            )
        if self.terminated is not None and self.terminated.shape != self.mask.shape:
            raise ValueError(
                f"RolloutBatch: terminated must have shape {tuple(self.mask.shape)}, got {tuple(self.terminated.shape)}"
            )

    def __getitem__(self, rows: torch.Tensor) -> RolloutBatch:
        return RolloutBatch(
            self.observations[rows],
            self.actions[rows],
            self.next_observations[rows],
            self.mask[rows],
            None if self.features is None else self.features[rows],
            None if self.terminated is None else self.terminated[rows],
        )

    def all_observations(self) -> torch.Tensor:
        """``(N, L + 1, D)``: o_0 … o_L."""
        return torch.cat([self.observations[:, :1], self.next_observations], dim=1)

    @classmethod
    def from_rollouts(
        cls, segments: RolloutSegments, encoder: ObservationEncoder, device: torch.device | str = "cpu"
    ) -> RolloutBatch:
        """The segments' observations encoded, ``mask = 1 − absorbing`` and the terminations."""
        if segments.observation_shape != encoder.shape:
            raise ValueError(
                f"segments: observation shape {segments.observation_shape} does not match the model's "
                f"{encoder.shape}"
            )
        obs = encoder.tensor(segments.observations, device)
        return cls(
            obs[:, :-1],
            torch.tensor(np.array(segments.actions), dtype=torch.int64, device=device),
            obs[:, 1:],
            torch.tensor(~segments.absorbing, dtype=torch.float64, device=device),
            None,
            torch.tensor(np.array(segments.terminated), dtype=torch.float64, device=device),
        )


def rollout_pairs(
    prefs: RolloutPreferences, encoder: ObservationEncoder, device: torch.device | str = "cpu"
) -> PairBatch:
    """The labelled pairs of ``prefs`` (labels ``P(first ≻ second)``) as tensors.

    Raises:
        ValueError: no pairs, or observations that do not fit ``encoder``.
    """
    if not isinstance(prefs, RolloutPreferences):
        raise TypeError(f"prefs: expected RolloutPreferences, got {type(prefs).__name__}")
    if len(prefs) == 0:
        raise ValueError("prefs: no preference pairs")
    return PairBatch(
        RolloutBatch.from_rollouts(prefs.first, encoder, device),
        RolloutBatch.from_rollouts(prefs.second, encoder, device),
        torch.as_tensor(np.array(prefs.labels), dtype=torch.float64, device=device),
    )
