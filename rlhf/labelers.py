"""Exact segment statistics and synthetic preference labelers (thesis §2, Eqs. 2–5; SPEC §2).

Segment statistics, computed exactly from an MDP's arrays (with :mod:`rlhf.planning`):

* **partial return** (Eq. 2): ``Σ_t r(s_t, a_t, s_{t+1})``, undiscounted, over the *realised*
  transitions (from an ``(S, A, S)`` reward tensor, e.g. ``feature_matrix @ w``);
* **regret**, general form (Eq. 5): ``regret(σ) = Σ_t [V*(s_t) − Q*(s_t, a_t)] = −Σ_t A*(s_t, a_t)``;
* **regret**, deterministic form (Eqs. 3–4): ``regret_d(σ) = V*(s_0) − (Σ_t r_t + V*(s_L))``.

On a deterministic MDP at γ = 1 the two regret forms agree exactly (the sum telescopes). At γ < 1 they
differ: ``Σ_t −A*(s_t, a_t) = V*(s_0) − Σ_t r_t − γ V*(s_L) + (1 − γ) Σ_{t=1}^{L−1} V*(s_t)``, so
``regret − regret_d = (1 − γ) Σ_{t=1}^{L} V*(s_t)``. Both are zero-or-positive only for the general
form (``A* ≤ 0``); use the general form for labels. Transitions from the absorbing state contribute 0
to every statistic (the MDP arrays give terminal states zero reward, and planning gives them Q = V = 0).

Labelers are callables ``(first, second) -> labels (N,)`` with ``labels = P(first ≻ second)``:

* ``noise="noiseless"``: the sign rule on ``Δ = score(first) − score(second)``: 1 if ``Δ > 0``, 0 if
  ``Δ < 0``, 0.5 on a tie. A tie is ``|Δ| ≤ tie_tol · max(1, |score(first)|, |score(second)|)``
  (default ``tie_tol = 1e-9``) so that round-off between equal-valued paths (e.g. ``V*`` from a linear
  solve) does not flip a label. Integer-reward tasks have real differences ≥ 1, far above it.
* ``noise="stochastic"``: the Boltzmann model ``P = logistic(β Δ)`` (computed with ``scipy.special.expit``,
  stable for any ``Δ``), then one Bernoulli draw per pair from an explicit ``rng``: labels in ``{0, 1}``.

``score`` is the partial return for :class:`PartialReturnLabeler` and ``−regret`` for
:class:`RegretLabeler`, so ``P_regret(σ1 ≻ σ2) = logistic(β (regret(σ2) − regret(σ1)))`` (Eq. 6).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Union

import numpy as np
import scipy.sparse as sp
import scipy.special
from numpy.typing import NDArray

from rlhf.arrays import readonly
from rlhf.datasets import PreferenceDataset
from rlhf.planning import DEFAULT_GAMMA, value_iteration
from rlhf.segments import DEFAULT_SEGMENT_LENGTH, Segments, sample_pairs
from rlhf.types import MDPArrays, TabularMDP, as_tabular_mdp

LabelModel = Literal["regret", "partial_return"]
Noise = Literal["noiseless", "stochastic"]
LABEL_MODELS: tuple[str, ...] = ("regret", "partial_return")
NOISE_MODELS: tuple[str, ...] = ("noiseless", "stochastic")

DEFAULT_TIE_TOL = 1e-9
"""Relative tolerance under which two segment scores count as tied (label 0.5)."""


# --------------------------------------------------------------------------- statistics


def transition_rewards(
    feature_matrix: NDArray[np.float64], reward_weights: NDArray[np.float64]
) -> NDArray[np.float64]:
    """``r(s, a, s') = φ(s, a, s')ᵀ w`` as an ``(S, A, S)`` tensor.

    Args:
        feature_matrix: ``(S, A, S, K)``.
        reward_weights: ``(K,)``.
    """
    fm = np.asarray(feature_matrix, dtype=np.float64)
    w = np.asarray(reward_weights, dtype=np.float64)
    if fm.ndim != 4 or fm.shape[0] != fm.shape[2]:
        raise ValueError(f"feature_matrix: expected shape (S, A, S, K), got {fm.shape}")
    if w.shape != (fm.shape[3],) or not np.all(np.isfinite(w)):
        raise ValueError(f"reward_weights: expected {fm.shape[3]} finite numbers, got shape {w.shape}")
    return fm @ w


def _reward_weights(arrays: MDPArrays, reward_weights: NDArray[np.float64] | None) -> NDArray[np.float64]:
    if reward_weights is None:
        if arrays.reward_weights is None:
            raise ValueError("reward_weights: not given, and the MDP has no reward_weights attribute")
        return arrays.reward_weights
    return np.asarray(reward_weights, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class TransitionReward:
    """The true reward of realised transitions, ``r(s, a, s') = φ(s, a, s')ᵀ w``, read on demand.

    It holds the MDP (its transitions) and ``w``, never an ``(S, A, S)`` tensor, so its memory grows with
    the number of transitions, not with ``S²``: a 10,000-state board's dense ``(S, A, S, K)`` features
    would take 19 GB. φ is the MDP's realised features (:meth:`rlhf.types.MDPArrays.transition_features`:
    the MDP's ``features(s, a, s')`` where it declares them, else its ``feature_matrix``), zero for
    transitions from absorbing states, so every value equals ``(feature_matrix @ w)[s, a, s']``.
    """

    mdp: MDPArrays = field(repr=False)
    """The MDP whose features are read."""
    weights: NDArray[np.float64] = field(repr=False)
    """``(K,)``: w."""

    def __post_init__(self) -> None:
        if not isinstance(self.mdp, MDPArrays):
            raise ValueError(
                f"TransitionReward: mdp must be MDPArrays (rlhf.types.as_tabular_mdp), got {type(self.mdp).__name__}"
            )
        w = np.asarray(self.weights, dtype=np.float64)
        if w.shape != (self.mdp.n_features,) or not np.all(np.isfinite(w)):
            raise ValueError(
                f"reward_weights: expected {self.mdp.n_features} finite numbers, got shape {w.shape}"
            )
        object.__setattr__(self, "weights", readonly(w, np.float64))

    @property
    def n_states(self) -> int:
        return self.mdp.n_states

    @property
    def n_actions(self) -> int:
        return self.mdp.n_actions

    def __call__(
        self, state: NDArray[np.int64], action: NDArray[np.int64], next_state: NDArray[np.int64]
    ) -> NDArray[np.float64]:
        """``(...)``: r(s, a, s') for index arrays of one shape."""
        r: NDArray[np.float64] = self.mdp.transition_features(state, action, next_state) @ self.weights
        return r

    def returns(self, segments: Segments) -> NDArray[np.float64]:
        """``(N,)``: Σ_t r(s_t, a_t, s_{t+1}) over each segment's realised transitions (Eq. 2)."""
        states = segments.states
        out: NDArray[np.float64] = self(states[:, :-1], segments.actions, states[:, 1:]).sum(axis=1)
        return out

    def expected(self, drop_next: NDArray[np.bool_] | None = None) -> NDArray[np.float64]:
        """``(S, A)``: ``R(s, a) = Σ_s' P(s'|s, a) r(s, a, s')``, summed over the non-zeros of ``P`` only
        (and over the next states ``s'`` where ``drop_next (S,)`` is false, if given)."""
        s_count, a_count = self.n_states, self.n_actions
        p = self.mdp.transition
        if sp.issparse(p):
            coo = sp.coo_matrix(p)
            rows, cols, probs = coo.row.astype(np.int64), coo.col.astype(np.int64), coo.data
        else:
            flat = np.asarray(p).reshape(s_count * a_count, s_count)
            rows, cols = np.nonzero(flat)
            probs = flat[rows, cols]
        if drop_next is not None:
            keep = ~np.asarray(drop_next, dtype=bool)[cols]
            rows, cols, probs = rows[keep], cols[keep], probs[keep]
        r = self(rows // a_count, rows % a_count, cols)
        expected = np.bincount(rows, weights=probs * r, minlength=s_count * a_count).astype(np.float64)
        return expected.reshape(s_count, a_count)


RealisedReward = Union[NDArray[np.float64], TransitionReward]
"""A reward of realised transitions: an ``(S, A, S)`` tensor, an ``(S, A)`` table (deterministic MDPs) or
a :class:`TransitionReward`."""


def _check_segments(segments: Segments, n_states: int, n_actions: int, name: str = "segments") -> None:
    if not isinstance(segments, Segments):
        raise ValueError(f"{name}: expected Segments, got {type(segments).__name__}")
    try:
        segments.check_mdp(n_states, n_actions)
    except ValueError as e:
        raise ValueError(f"{name}: {e}") from None


def partial_return(segments: Segments, reward: RealisedReward) -> NDArray[np.float64]:
    """Partial return ``Σ_t r(s_t, a_t, s_{t+1})`` (Eq. 2), undiscounted, ``(N,)``.

    Args:
        segments: ``N`` segments.
        reward: a :class:`TransitionReward`, an ``(S, A, S)`` reward of each realised transition, or an
            ``(S, A)`` table ``r(s, a)`` (equal to the realised reward only on deterministic MDPs).
    """
    if isinstance(reward, TransitionReward):
        _check_segments(segments, reward.n_states, reward.n_actions)
        return reward.returns(segments)
    r = np.asarray(reward, dtype=np.float64)
    if r.ndim == 3 and r.shape[0] == r.shape[2]:
        _check_segments(segments, r.shape[0], r.shape[1])
        return segments.transition_returns(r)
    if r.ndim == 2:
        _check_segments(segments, r.shape[0], r.shape[1])
        return segments.returns(r)
    raise ValueError(f"reward: expected shape (S, A, S) or (S, A), got {r.shape}")


def regret(segments: Segments, advantages: NDArray[np.float64]) -> NDArray[np.float64]:
    """Regret, general form (Eq. 5): ``regret(σ) = −Σ_t A*(s_t, a_t)``, ``(N,)``; ≥ 0, 0 iff optimal.

    Args:
        segments: ``N`` segments.
        advantages: ``(S, A)`` optimal advantages ``A* = Q* − V*`` (e.g.
            :attr:`rlhf.planning.ValueIterationResult.advantages`; zero on terminal states).
    """
    adv = np.asarray(advantages, dtype=np.float64)
    if adv.ndim != 2:
        raise ValueError(f"advantages: expected shape (S, A), got {adv.shape}")
    _check_segments(segments, adv.shape[0], adv.shape[1])
    return -segments.returns(adv)


def regret_deterministic(
    segments: Segments, reward: RealisedReward, values: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Regret, deterministic form (Eqs. 3–4): ``V*(s_0) − (Σ_t r_t + V*(s_L))``, ``(N,)``.

    Equal to :func:`regret` on deterministic MDPs at γ = 1; at γ < 1,
    ``regret − regret_deterministic = (1 − γ) Σ_{t=1}^{L} V*(s_t)``.

    Args:
        segments: ``N`` segments.
        reward: the true reward, as in :func:`partial_return`.
        values: ``(S,)`` optimal values V* (0 on terminal states).
    """
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 1:
        raise ValueError(f"values: expected shape (S,), got {v.shape}")
    pr = partial_return(segments, reward)
    s_count = reward.n_states if isinstance(reward, TransitionReward) else np.asarray(reward).shape[0]
    if s_count != v.shape[0]:
        raise ValueError(f"values: expected shape ({s_count},), got {v.shape}")
    return v[segments.start_states] - (pr + v[segments.end_states])


@dataclass(frozen=True, eq=False)
class SegmentStatistics:
    """The exact quantities of one MDP under one reward that segment statistics need.

    Build it with :meth:`from_mdp`; arrays are read-only. Memory grows with the MDP's transitions, not
    with ``S²``: the realised reward is read from the MDP's features on demand (:class:`TransitionReward`).
    """

    reward: TransitionReward = field(repr=False)
    """r(s, a, s') of realised transitions (zero from terminal states)."""
    values: NDArray[np.float64] = field(repr=False)
    """``(S,)``: V* at :attr:`gamma`."""
    advantages: NDArray[np.float64] = field(repr=False)
    """``(S, A)``: A* = Q* − V* at :attr:`gamma` (max over actions 0; zero on terminal states)."""
    gamma: float
    converged: bool = True
    """Whether value iteration converged."""
    diverged: bool = False
    """γ = 1: V* = +∞ somewhere (a loop that pays reward), see :class:`rlhf.planning.ValueIterationResult`."""

    def __post_init__(self) -> None:
        if not isinstance(self.reward, TransitionReward):
            raise ValueError(
                f"SegmentStatistics: reward must be a TransitionReward, got {type(self.reward).__name__}"
            )
        s, a = self.reward.n_states, self.reward.n_actions
        if np.shape(self.values) != (s,) or np.shape(self.advantages) != (s, a):
            raise ValueError(
                f"SegmentStatistics: expected values ({s},) and advantages ({s}, {a}), got "
                f"{np.shape(self.values)} and {np.shape(self.advantages)}"
            )
        for name in ("values", "advantages"):
            object.__setattr__(self, name, readonly(getattr(self, name), np.float64))

    @classmethod
    def from_mdp(
        cls,
        mdp: TabularMDP | MDPArrays,
        reward_weights: NDArray[np.float64] | None = None,
        gamma: float = DEFAULT_GAMMA,
    ) -> SegmentStatistics:
        """From any :class:`~rlhf.types.TabularMDP` (``reward_weights`` default: ``mdp.reward_weights``).

        ``r = φ(s, a, s')ᵀ w``; V*, A* by :func:`rlhf.planning.value_iteration` on the expected reward
        ``R(s, a) = Σ_s' P(s'|s,a) r(s, a, s')`` (exact linear-solve finish for γ < 1), on the MDP's
        sparse transitions where it offers them.
        """
        arrays = as_tabular_mdp(mdp)
        reward = TransitionReward(arrays, _reward_weights(arrays, reward_weights))
        res = value_iteration(arrays.transition, reward.expected(), arrays.terminal_mask, gamma)
        return cls(reward, res.values, res.advantages, float(gamma), bool(res.converged), bool(res.diverged))

    @property
    def n_states(self) -> int:
        return self.reward.n_states

    @property
    def n_actions(self) -> int:
        return self.reward.n_actions

    def partial_return(self, segments: Segments) -> NDArray[np.float64]:
        """``(N,)``: Σ_t r_t (Eq. 2)."""
        return partial_return(segments, self.reward)

    def regret(self, segments: Segments) -> NDArray[np.float64]:
        """``(N,)``: −Σ_t A*(s_t, a_t) (Eq. 5)."""
        return regret(segments, self.advantages)

    def regret_deterministic(self, segments: Segments) -> NDArray[np.float64]:
        """``(N,)``: V*(s_0) − (Σ_t r_t + V*(s_L)) (Eqs. 3–4)."""
        return regret_deterministic(segments, self.reward, self.values)

    def start_values(self, segments: Segments) -> NDArray[np.float64]:
        """``(N,)``: V*(s_0)."""
        _check_segments(segments, self.n_states, self.n_actions)
        return self.values[segments.start_states]

    def end_values(self, segments: Segments) -> NDArray[np.float64]:
        """``(N,)``: V*(s_L) (0 if the segment ended in a terminal state)."""
        _check_segments(segments, self.n_states, self.n_actions)
        return self.values[segments.end_states]


# --------------------------------------------------------------------------- label rules


def boltzmann_probability(delta: NDArray[np.float64], beta: float = 1.0) -> NDArray[np.float64]:
    """``P(first ≻ second) = logistic(β Δ)``, stable for any ``Δ`` (``(N,)`` in, ``(N,)`` out)."""
    p: NDArray[np.float64] = scipy.special.expit(beta * np.asarray(delta, dtype=np.float64))
    return p


def noiseless_labels(
    score_first: NDArray[np.float64], score_second: NDArray[np.float64], tie_tol: float = DEFAULT_TIE_TOL
) -> NDArray[np.float64]:
    """Sign rule: 1 if ``score_first > score_second``, 0 if lower, 0.5 on a tie (``(N,)``).

    A tie is ``|Δ| ≤ tie_tol · max(1, |score_first|, |score_second|)``.
    """
    a = np.asarray(score_first, dtype=np.float64)
    b = np.asarray(score_second, dtype=np.float64)
    delta = a - b
    scale = np.maximum(1.0, np.maximum(np.abs(a), np.abs(b)))
    labels = np.where(delta > 0, 1.0, 0.0)
    return np.where(np.abs(delta) <= tie_tol * scale, 0.5, labels)


@dataclass(frozen=True, eq=False, kw_only=True)
class _Labeler:
    noise: Noise = "noiseless"
    """``"noiseless"`` (sign rule, ties 0.5) or ``"stochastic"`` (Boltzmann draw)."""
    beta: float = 1.0
    """Boltzmann scale β > 0 of the stochastic labels and of :meth:`probabilities`."""
    rng: np.random.Generator | None = field(default=None, repr=False)
    """Default generator for stochastic labels (a call's ``rng`` argument takes precedence)."""
    tie_tol: float = DEFAULT_TIE_TOL
    """Relative tie tolerance of the noiseless rule."""

    def __post_init__(self) -> None:
        name = type(self).__name__
        if self.noise not in NOISE_MODELS:
            raise ValueError(f"{name}: noise must be one of {NOISE_MODELS}, got {self.noise!r}")
        if not (np.isfinite(self.beta) and self.beta > 0):
            raise ValueError(f"{name}: beta must be a finite number > 0, got {self.beta!r}")
        if not (np.isfinite(self.tie_tol) and self.tie_tol >= 0):
            raise ValueError(f"{name}: tie_tol must be a finite number >= 0, got {self.tie_tol!r}")
        if self.rng is not None and not isinstance(self.rng, np.random.Generator):
            raise ValueError(f"{name}: rng must be a numpy.random.Generator, got {type(self.rng).__name__}")

    def scores(self, segments: Segments) -> NDArray[np.float64]:
        """``(N,)``: the statistic the model prefers larger."""
        raise NotImplementedError

    def _pair_scores(
        self, first: Segments, second: Segments
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        if not isinstance(first, Segments) or not isinstance(second, Segments):
            raise ValueError("labeler: first and second must be Segments")
        if len(first) != len(second):
            raise ValueError(f"labeler: first has {len(first)} segments but second has {len(second)}")
        return self.scores(first), self.scores(second)

    def delta(self, first: Segments, second: Segments) -> NDArray[np.float64]:
        """``(N,)``: ``Δ = score(first) − score(second)``."""
        a, b = self._pair_scores(first, second)
        delta: NDArray[np.float64] = a - b
        return delta

    def probabilities(self, first: Segments, second: Segments) -> NDArray[np.float64]:
        """``(N,)``: the Boltzmann model ``P(first ≻ second) = logistic(β Δ)``."""
        return boltzmann_probability(self.delta(first, second), self.beta)

    def __call__(
        self, first: Segments, second: Segments, rng: np.random.Generator | None = None
    ) -> NDArray[np.float64]:
        """Labels ``P(first ≻ second)`` ``(N,)``: {0, 0.5, 1} if noiseless, {0, 1} if stochastic.

        Raises:
            ValueError: stochastic labels without a generator (neither ``rng`` nor ``self.rng``).
        """
        a, b = self._pair_scores(first, second)
        if self.noise == "noiseless":
            return noiseless_labels(a, b, self.tie_tol)
        gen = rng if rng is not None else self.rng
        if gen is None:
            raise ValueError(f"{type(self).__name__}: stochastic labels need an rng (numpy.random.Generator)")
        p = boltzmann_probability(a - b, self.beta)
        return (gen.random(p.shape[0]) < p).astype(np.float64)


@dataclass(frozen=True, eq=False)
class PartialReturnLabeler(_Labeler):
    """Labels by partial return (Eq. 2): ``Δ = Σ_σ1 r − Σ_σ2 r``.

    Args:
        reward: the true reward of each transition: a :class:`TransitionReward` (what :meth:`from_mdp`
            builds), an ``(S, A, S)`` tensor, or an ``(S, A)`` table on deterministic MDPs.
        noise, beta, rng, tie_tol: see the module docstring.
    """

    reward: RealisedReward = field(repr=False)
    """A :class:`TransitionReward`, or an ``(S, A, S)`` (or ``(S, A)``) array: the true reward."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if isinstance(self.reward, TransitionReward):
            return
        r = np.asarray(self.reward, dtype=np.float64)
        if not ((r.ndim == 3 and r.shape[0] == r.shape[2]) or r.ndim == 2) or r.size == 0:
            raise ValueError(f"PartialReturnLabeler: reward must be (S, A, S) or (S, A), got shape {r.shape}")
        if not np.all(np.isfinite(r)):
            raise ValueError("PartialReturnLabeler: reward contains NaN or infinite values")
        object.__setattr__(self, "reward", readonly(r, np.float64))

    @classmethod
    def from_mdp(
        cls,
        mdp: TabularMDP | MDPArrays,
        reward_weights: NDArray[np.float64] | None = None,
        gamma: float | None = None,
        *,
        noise: Noise = "noiseless",
        beta: float = 1.0,
        rng: np.random.Generator | None = None,
        tie_tol: float = DEFAULT_TIE_TOL,
    ) -> PartialReturnLabeler:
        """From any TabularMDP: ``r = φ(s, a, s')ᵀ w`` read on demand (``w`` default: ``mdp.reward_weights``).

        ``gamma`` is accepted so both labelers share one signature; it is unused (partial return is
        undiscounted, Eq. 2).
        """
        del gamma
        arrays = as_tabular_mdp(mdp)
        reward = TransitionReward(arrays, _reward_weights(arrays, reward_weights))
        return cls(reward, noise=noise, beta=beta, rng=rng, tie_tol=tie_tol)

    def scores(self, segments: Segments) -> NDArray[np.float64]:
        """``(N,)``: partial return."""
        return partial_return(segments, self.reward)


@dataclass(frozen=True, eq=False)
class RegretLabeler(_Labeler):
    """Labels by regret (Eq. 5–6): ``Δ = regret(σ2) − regret(σ1)`` with ``regret = −Σ_t A*``.

    Args:
        advantages: ``(S, A)`` optimal advantages A* under the true reward.
        noise, beta, rng, tie_tol: see the module docstring.
    """

    advantages: NDArray[np.float64] = field(repr=False)
    """``(S, A)``: A* under the true reward."""

    def __post_init__(self) -> None:
        super().__post_init__()
        adv = np.asarray(self.advantages, dtype=np.float64)
        if adv.ndim != 2 or adv.size == 0:
            raise ValueError(f"RegretLabeler: advantages must be (S, A), got shape {adv.shape}")
        if not np.all(np.isfinite(adv)):
            raise ValueError("RegretLabeler: advantages contain NaN or infinite values")
        if adv.max() > 1e-8 * max(1.0, float(np.abs(adv).max())):
            raise ValueError(
                f"RegretLabeler: optimal advantages must be <= 0 (A* = Q* − V*), found {adv.max():.6g}"
            )
        object.__setattr__(self, "advantages", readonly(adv, np.float64))

    @classmethod
    def from_mdp(
        cls,
        mdp: TabularMDP | MDPArrays,
        reward_weights: NDArray[np.float64] | None = None,
        gamma: float = DEFAULT_GAMMA,
        *,
        noise: Noise = "noiseless",
        beta: float = 1.0,
        rng: np.random.Generator | None = None,
        tie_tol: float = DEFAULT_TIE_TOL,
    ) -> RegretLabeler:
        """From any TabularMDP: A* by exact value iteration at ``gamma`` under ``w``.

        Raises:
            ValueError: if V* is infinite (γ = 1 and a loop that pays reward forever), since A* and the
                labels would then be meaningless.
        """
        stats = SegmentStatistics.from_mdp(mdp, reward_weights, gamma)
        if stats.diverged:
            raise ValueError(
                f"RegretLabeler: V* is infinite at gamma = {gamma} (a loop pays reward forever), so "
                "regret is undefined; use gamma < 1 or a reward without loops that pay"
            )
        return cls(stats.advantages, noise=noise, beta=beta, rng=rng, tie_tol=tie_tol)

    def scores(self, segments: Segments) -> NDArray[np.float64]:
        """``(N,)``: −regret (Σ_t A*)."""
        return -regret(segments, self.advantages)


# --------------------------------------------------------------------------- datasets


def make_synthetic_dataset(
    mdp: TabularMDP | MDPArrays,
    n_pairs: int,
    rng: np.random.Generator,
    *,
    label_model: LabelModel = "regret",
    noise: Noise = "noiseless",
    beta: float = 1.0,
    length: int = DEFAULT_SEGMENT_LENGTH,
    exclude_absorbing: bool = False,
    same_start: bool = False,
    gamma: float = DEFAULT_GAMMA,
    reward_weights: NDArray[np.float64] | None = None,
) -> PreferenceDataset:
    """Sample ``n_pairs`` segment pairs and label them with the true reward.

    Start states are uniform over the support of ``mdp.initial_state_dist``, actions uniformly random,
    next states drawn from the (possibly stochastic) dynamics (:func:`rlhf.segments.sample_pairs`).

    Args:
        mdp: any :class:`~rlhf.types.TabularMDP` (with ``reward_weights`` unless given).
        n_pairs: number of pairs.
        rng: the only source of randomness (segments, then stochastic labels).
        label_model: ``"regret"`` (Eq. 5 at ``gamma``) or ``"partial_return"`` (Eq. 2).
        noise: ``"noiseless"`` or ``"stochastic"`` (Boltzmann with scale ``beta``).
        beta: Boltzmann scale (> 0).
        length: L, transitions per segment.
        exclude_absorbing: resample segments with transitions from the absorbing state (REFERENCE A6).
        same_start: both segments of a pair start in the same state.
        gamma: discount of V*/A* for the regret model.
        reward_weights: ``(K,)``; default ``mdp.reward_weights``.

    Returns:
        A :class:`PreferenceDataset` whose metadata records these settings (``"source": "synthetic"``).
    """
    if label_model not in LABEL_MODELS:
        raise ValueError(f"label_model must be one of {LABEL_MODELS}, got {label_model!r}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    arrays = as_tabular_mdp(mdp)
    labeler: _Labeler
    if label_model == "regret":
        labeler = RegretLabeler.from_mdp(arrays, reward_weights, gamma, noise=noise, beta=beta)
    else:
        labeler = PartialReturnLabeler.from_mdp(arrays, reward_weights, noise=noise, beta=beta)
    first, second = sample_pairs(
        arrays.transition,
        n_pairs,
        rng,
        length=length,
        start_dist=arrays.initial_state_dist,
        terminal_mask=arrays.terminal_mask,
        exclude_absorbing=exclude_absorbing,
        same_start=same_start,
    )
    labels = labeler(first, second, rng=rng)
    metadata = {
        "source": "synthetic",
        "label_model": label_model,
        "noise": noise,
        "beta": float(beta),
        "gamma": float(gamma),
        "length": int(length),
        "exclude_absorbing": bool(exclude_absorbing),
        "same_start": bool(same_start),
    }
    return PreferenceDataset(first, second, labels, metadata)
