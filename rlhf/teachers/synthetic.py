"""Synthetic teachers (partial return, regret) with BPref-style irrationalities, and :func:`label_pairs`.

See :mod:`rlhf.teachers` for the models and the order in which the irrationalities apply.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from rlhf.labelers import DEFAULT_TIE_TOL, NOISE_MODELS, Noise, boltzmann_probability, noiseless_labels
from rlhf.rollouts import RolloutPreferences, RolloutSegments
from rlhf.teachers.oracles import AdvantageOracle

__all__ = ["PartialReturnTeacher", "RegretTeacher", "Teacher", "TeacherModel", "label_pairs"]

TeacherModel = Literal["partial_return", "regret"]


@runtime_checkable
class Teacher(Protocol):
    """``(first, second) -> labels (N,)``: ``P(first ≻ second)``, NaN where the pair was skipped."""

    def __call__(
        self, first: RolloutSegments, second: RolloutSegments, rng: np.random.Generator | None = None
    ) -> NDArray[np.float64]: ...


def _check_rng(rng: Any, name: str) -> None:
    if rng is not None and not isinstance(rng, np.random.Generator):
        raise TypeError(f"{name}: rng must be a numpy.random.Generator, got {type(rng).__name__}")


@dataclass(frozen=True, eq=False, kw_only=True)
class _Teacher:
    noise: Noise = "noiseless"
    """``"noiseless"`` (sign rule, ties 0.5) or ``"stochastic"`` (Boltzmann draw)."""
    beta: float = 1.0
    """Boltzmann scale β > 0 of stochastic labels and :meth:`probabilities`."""
    rng: np.random.Generator | None = field(default=None, repr=False)
    """Default generator (a call's ``rng`` takes precedence)."""
    myopic_gamma: float = 1.0
    """γ_m ∈ (0, 1]: weight γ_m^(L−1−t) of transition t in the preference (1 = off)."""
    mistake_rate: float = 0.0
    """ε ∈ [0, 1]: probability of flipping each label."""
    skip_threshold: float | None = None
    """Skip a pair when ``max(S1, S2) ≤ skip_threshold`` (None = never)."""
    equal_threshold: float = 0.0
    """Label 0.5 when ``|S1 − S2| < equal_threshold`` (0 = off)."""
    tie_tol: float = DEFAULT_TIE_TOL
    """Relative tie tolerance of the noiseless rule."""

    model: TeacherModel = field(init=False)

    def __post_init__(self) -> None:
        name = type(self).__name__
        if self.noise not in NOISE_MODELS:
            raise ValueError(f"{name}: noise must be one of {NOISE_MODELS}, got {self.noise!r}")
        if not (np.isfinite(self.beta) and self.beta > 0):
            raise ValueError(f"{name}: beta must be a finite number > 0, got {self.beta!r}")
        if not (0.0 < self.myopic_gamma <= 1.0):
            raise ValueError(f"{name}: myopic_gamma must be in (0, 1], got {self.myopic_gamma!r}")
        if not (0.0 <= self.mistake_rate <= 1.0):
            raise ValueError(
                f"{name}: mistake_rate must be a probability in [0, 1], got {self.mistake_rate!r}"
            )
        if self.skip_threshold is not None and not np.isfinite(self.skip_threshold):
            raise ValueError(
                f"{name}: skip_threshold must be a finite number or None, got {self.skip_threshold!r}"
            )
        if not (np.isfinite(self.equal_threshold) and self.equal_threshold >= 0):
            raise ValueError(
                f"{name}: equal_threshold must be a finite number >= 0, got {self.equal_threshold!r}"
            )
        if not (np.isfinite(self.tie_tol) and self.tie_tol >= 0):
            raise ValueError(f"{name}: tie_tol must be a finite number >= 0, got {self.tie_tol!r}")
        _check_rng(self.rng, name)

    # ----------------------------------------------------------------- scores
    def transition_scores(self, segments: RolloutSegments) -> NDArray[np.float64]:
        """``(N, L)``: ``g`` of each transition (Eq. 8)."""
        raise NotImplementedError

    def scores(self, segments: RolloutSegments) -> NDArray[np.float64]:
        """``(N,)``: ``S = Σ_t g_t`` (undiscounted: partial return, or −regret)."""
        return np.asarray(self.transition_scores(segments).sum(axis=1))

    def myopic_scores(self, segments: RolloutSegments) -> NDArray[np.float64]:
        """``(N,)``: ``Σ_t γ_m^(L−1−t) g_t`` (equal to :meth:`scores` when γ_m = 1)."""
        g = self.transition_scores(segments)
        if self.myopic_gamma == 1.0:
            return np.asarray(g.sum(axis=1))
        weights = self.myopic_gamma ** np.arange(g.shape[1] - 1, -1, -1, dtype=np.float64)
        return np.asarray(g @ weights)

    def _check_pair(self, first: RolloutSegments, second: RolloutSegments) -> None:
        if not isinstance(first, RolloutSegments) or not isinstance(second, RolloutSegments):
            raise ValueError(f"{type(self).__name__}: first and second must be RolloutSegments")
        if len(first) != len(second):
            raise ValueError(
                f"{type(self).__name__}: first has {len(first)} segments but second has {len(second)}"
            )

    def probabilities(self, first: RolloutSegments, second: RolloutSegments) -> NDArray[np.float64]:
        """``(N,)``: ``logistic(β Δ)`` of the (myopic) score difference, before skips and mistakes."""
        self._check_pair(first, second)
        return boltzmann_probability(self.myopic_scores(first) - self.myopic_scores(second), self.beta)

    def __call__(
        self, first: RolloutSegments, second: RolloutSegments, rng: np.random.Generator | None = None
    ) -> NDArray[np.float64]:
        """Labels ``P(first ≻ second)`` ``(N,)``, NaN for skipped pairs (see the module docstring).

        Raises:
            ValueError: stochastic labels or mistakes without a generator.
        """
        self._check_pair(first, second)
        _check_rng(rng, type(self).__name__)
        gen = rng if rng is not None else self.rng
        if gen is None and (self.noise == "stochastic" or self.mistake_rate > 0):
            raise ValueError(
                f"{type(self).__name__}: stochastic labels and mistakes need an rng (numpy.random.Generator)"
            )
        g1, g2 = self.transition_scores(first), self.transition_scores(second)
        s1, s2 = g1.sum(axis=1), g2.sum(axis=1)
        if self.myopic_gamma != 1.0:
            weights = self.myopic_gamma ** np.arange(g1.shape[1] - 1, -1, -1, dtype=np.float64)
            d1, d2 = g1 @ weights, g2 @ weights
        else:
            d1, d2 = s1, s2
        n = s1.shape[0]
        if self.noise == "noiseless":
            labels = noiseless_labels(d1, d2, self.tie_tol)
        else:
            assert gen is not None
            labels = (gen.random(n) < boltzmann_probability(d1 - d2, self.beta)).astype(np.float64)
        if self.mistake_rate > 0:
            assert gen is not None
            flip = gen.random(n) < self.mistake_rate
            labels = np.where(flip, 1.0 - labels, labels)
        if self.equal_threshold > 0:
            labels = np.where(np.abs(s1 - s2) < self.equal_threshold, 0.5, labels)
        if self.skip_threshold is not None:
            labels = np.where(np.maximum(s1, s2) <= self.skip_threshold, np.nan, labels)
        return np.asarray(labels, dtype=np.float64)

    def settings(self) -> dict[str, Any]:
        """JSON-able description (for a dataset's metadata)."""
        return {
            "teacher": self.model,
            "noise": self.noise,
            "beta": float(self.beta),
            "myopic_gamma": float(self.myopic_gamma),
            "mistake_rate": float(self.mistake_rate),
            "skip_threshold": None if self.skip_threshold is None else float(self.skip_threshold),
            "equal_threshold": float(self.equal_threshold),
        }


@dataclass(frozen=True, eq=False, kw_only=True)
class PartialReturnTeacher(_Teacher):
    """Prefers the segment with the larger (myopic) sum of the env's rewards (Eq. 2).

    Keyword arguments: ``noise, beta, rng, myopic_gamma, mistake_rate, skip_threshold,
    equal_threshold, tie_tol`` (module docstring).
    """

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "model", "partial_return")

    def transition_scores(self, segments: RolloutSegments) -> NDArray[np.float64]:
        """``(N, L)``: the env's reward of each transition (0 where absorbing)."""
        return np.asarray(segments.rewards, dtype=np.float64)


@dataclass(frozen=True, eq=False, kw_only=True)
class RegretTeacher(_Teacher):
    """Prefers the segment with the smaller (myopic) regret ``−Σ_t A*(s_t, a_t)`` (Eqs. 5–6).

    Args:
        oracle: an :class:`AdvantageOracle` (:class:`TabularAdvantageOracle` where the MDP is known,
            :class:`DQNAdvantageOracle` otherwise).
        noise, beta, rng, myopic_gamma, mistake_rate, skip_threshold, equal_threshold, tie_tol: see the
            module docstring.
    """

    oracle: AdvantageOracle = field(repr=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        if not isinstance(self.oracle, AdvantageOracle):
            raise TypeError(
                "RegretTeacher: oracle must have transition_advantages(segments) (a TabularAdvantageOracle or "
                f"a DQNAdvantageOracle), got {type(self.oracle).__name__}"
            )
        object.__setattr__(self, "model", "regret")

    def transition_scores(self, segments: RolloutSegments) -> NDArray[np.float64]:
        """``(N, L)``: ``A*(s_t, a_t)`` (0 where absorbing)."""
        adv = np.asarray(self.oracle.transition_advantages(segments), dtype=np.float64)
        if adv.shape != segments.actions.shape:
            raise ValueError(
                f"RegretTeacher: oracle gave advantages {adv.shape}, expected {segments.actions.shape}"
            )
        return adv

    def settings(self) -> dict[str, Any]:
        return {**super().settings(), "oracle": type(self.oracle).__name__}


def label_pairs(
    first: RolloutSegments,
    second: RolloutSegments,
    teacher: Teacher,
    rng: np.random.Generator | None = None,
    metadata: Mapping[str, Any] | None = None,
) -> RolloutPreferences:
    """Label pairs with ``teacher`` and keep the answered ones as :class:`~rlhf.rollouts.RolloutPreferences`.

    The metadata records ``n_asked``, ``n_skipped``, the teacher's settings (for this module's teachers)
    and ``metadata``.
    """
    if not isinstance(teacher, Teacher):
        raise TypeError(
            f"label_pairs: teacher must be callable (first, second) -> labels, got {type(teacher).__name__}"
        )
    labels = np.asarray(teacher(first, second, rng), dtype=np.float64)
    if labels.shape != (len(first),):
        raise ValueError(
            f"label_pairs: teacher gave labels of shape {labels.shape}, expected ({len(first)},)"
        )
    keep = ~np.isnan(labels)
    meta: dict[str, Any] = {"n_asked": len(first), "n_skipped": int((~keep).sum())}
    if isinstance(teacher, _Teacher):
        meta.update(teacher.settings())
    meta.update(metadata or {})
    return RolloutPreferences(first[keep], second[keep], labels[keep], meta)
