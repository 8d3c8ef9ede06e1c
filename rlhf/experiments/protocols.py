"""The two protocols of the Â* experiments (thesis §7: Figs. 8–10, §7.3): ours and the authors'.

An independent audit of the authors' released code (REFERENCE; Stephanehk/Learning-OA-From-Prefs)
found that the published Figs. 9–10 follow from *protocol choices*, not from a bug on either side.
This module states both protocols as frozen settings and implements the pieces where they differ:

* **the "without absorbing transitions" rule** (:class:`WithoutRule`): ours resamples every *segment*
  that contains a transition *from* the absorbing state (a segment that enters a terminal state at
  its last step is kept); the authors' deletes every *pair* in which either segment has a terminal
  ``s_t`` or ``s_{t+1}`` (so it also loses every transition *into* a terminal) and resamples pairs,
  drawing ``5 × n_deleted`` candidates per round (:func:`touches_terminal`, :func:`authors_without_pairs`);
* **the Â* learner** (:class:`LearnerSettings`): ours full-batch Adam at 0.05, best-loss selection,
  zero initialisation; the authors' Adam at 2.0, 1000 full-batch steps, the last iterate, a seeded
  ``U(±1/√(S·A))`` initialisation (torch's ``Linear`` default for ``S·A`` one-hot inputs);
* **the noiseless labels** (:class:`LabelSettings`): both exact ``A*``; the authors' round the
  segment scores to 2 decimals before comparing (ties → 0.5), ours compare at a 1e−9 relative tolerance;
* **Q-learning** (:class:`QLearningSettings`, run by :mod:`rlhf.experiments.authors_qlearning`);
* **evaluation**: the authors' greedy policies are uniform over *exactly* equal maxima and
  near-optimal is ``≥ 0.9``; ours use a 1e−6 tolerance and ``> 0.9``.

:data:`PROJECT` and :data:`AUTHORS` are the two protocols; :func:`protocol_by_name` resolves a CLI
name. Everything here works on arrays of any :class:`~rlhf.types.TabularMDP`; nothing imports the
delivery domain.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Any, Literal

import numpy as np
import torch
from numpy.typing import NDArray

from rlhf.datasets import PreferenceDataset
from rlhf.labelers import RegretLabeler, SegmentStatistics, boltzmann_probability, noiseless_labels
from rlhf.planning import max_entropy_optimal_policy, policy_evaluation
from rlhf.segments import DEFAULT_SEGMENT_LENGTH, Segments, sample_pairs
from rlhf.types import MDPArrays, TabularMDP, as_tabular_mdp

__all__ = [
    "AUTHORS",
    "AUTHORS_RELEASED",
    "PROJECT",
    "PROTOCOLS",
    "LabelSettings",
    "LearnerSettings",
    "Protocol",
    "QLearningSettings",
    "WithoutRule",
    "authors_initial_table",
    "authors_without_pairs",
    "learn_advantage",
    "make_protocol_dataset",
    "near_optimal",
    "protocol_by_name",
    "released_values",
    "touches_terminal",
    "without_terminal_entering",
]

WithoutRule = Literal["from_absorbing", "touches_terminal"]
"""``"from_absorbing"`` (ours): resample segments with a transition from the absorbing state.
``"touches_terminal"`` (the authors'): drop and resample pairs where either segment has a terminal
``s_t`` or ``s_{t+1}``."""


@dataclass(frozen=True)
class LearnerSettings:
    """How Â* is fitted: a free ``(S, A)`` table under the partial-return form, full-batch Adam."""

    learning_rate: float
    n_steps: int
    select_best: bool
    """True: the parameters of the lowest training loss seen; False: the last iterate."""
    init: Literal["zeros", "uniform_fan_in"]
    """``"uniform_fan_in"``: ``U(±1/√(S·A))`` drawn from ``torch.Generator().manual_seed(init_seed)``."""
    init_seed: int | None = None
    """Seed of the uniform initialisation (the authors' ``torch.manual_seed(0)`` in every fit);
    ``None`` uses the cell's seed."""
    train_terminal_entering: bool = True
    """False: a transition *into* a terminal state contributes nothing to a segment's score (the
    released code's zeroed terminal-entering features), so a table entry reached only by such
    transitions keeps its initial value."""

    def __post_init__(self) -> None:
        if not (self.learning_rate > 0 and np.isfinite(self.learning_rate)):
            raise ValueError(f"LearnerSettings: learning_rate must be > 0, got {self.learning_rate}")
        if self.n_steps < 1:
            raise ValueError(f"LearnerSettings: n_steps must be >= 1, got {self.n_steps}")
        if self.init not in ("zeros", "uniform_fan_in"):
            raise ValueError(f"LearnerSettings: init must be 'zeros' or 'uniform_fan_in', got {self.init!r}")

    def as_cell(self) -> dict[str, Any]:
        """The JSON-able settings a cell carries; ``train_terminal_entering`` only when False, so cells
        made before the field existed keep their keys."""
        out = asdict(self)
        if self.train_terminal_entering:
            del out["train_terminal_entering"]
        return out


@dataclass(frozen=True)
class LabelSettings:
    """Synthetic regret labels from the exact ``A*`` of the true reward."""

    round_decimals: int | None
    """Noiseless labels: round each segment's score (Σ_t A*) to this many decimals and compare
    exactly (the authors': 2); ``None``: compare at :data:`rlhf.labelers.DEFAULT_TIE_TOL` (ours)."""
    values: Literal["exact", "released"] = "exact"
    """``"exact"``: a segment's score is ``Σ_t A*(s_t, a_t)`` (minus its regret, Eq. 5);
    ``"released"``: ``Σ_t r_t + V′(s_L) − V′(s_0)`` with ``V′`` the value of the maximum-entropy
    optimal policy under the reward with every terminal-entering transition's reward set to 0 (the
    released code's successor-feature values, REFERENCE A4; :func:`released_values`)."""

    def __post_init__(self) -> None:
        if self.values not in ("exact", "released"):
            raise ValueError(f"LabelSettings: values must be 'exact' or 'released', got {self.values!r}")


@dataclass(frozen=True)
class QLearningSettings:
    """Tabular Q-learning of Fig. 10 (:func:`rlhf.experiments.authors_qlearning.q_learning_curve`).

    Q₀ = 0; ε starts at ``eps0`` and is multiplied by ``eps_decay`` after every environment step
    (globally, across episodes); episodes start uniformly over the non-terminal start states and run
    to a terminal state or ``max_episode_steps``. The greedy policy is scored under the true reward
    after every ``eval_every`` units of the budget (episodes or environment steps), and after the
    first unit (episode 0 / step 0).
    """

    alpha: float = 0.5
    gamma: float = 0.999
    eps0: float = 0.4
    eps_decay: float = 0.99
    tie_break: Literal["first", "random"] = "first"
    """How the behaviour policy breaks exact ties of ``max_a Q``: the first index (the authors',
    ``np.argmax``) or uniformly at random (ours)."""
    budget_unit: Literal["episodes", "steps"] = "episodes"
    budget: int = 1600
    """Episodes after the first (the authors' 1601 episodes: 0 … 1600), or environment steps."""
    eval_every: int = 20
    max_episode_steps: int = 1000
    eval_tie_tol: float = 0.0
    """Evaluated greedy policy: uniform over actions within this of ``max_a Q`` (0: exact equality)."""

    def __post_init__(self) -> None:
        if not 0.0 < self.alpha <= 1.0:
            raise ValueError(f"QLearningSettings: alpha must be in (0, 1], got {self.alpha}")
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"QLearningSettings: gamma must be in [0, 1), got {self.gamma}")
        if not (0.0 <= self.eps0 <= 1.0 and 0.0 <= self.eps_decay <= 1.0):
            raise ValueError(
                f"QLearningSettings: eps0 and eps_decay must be in [0, 1], got {self.eps0}, {self.eps_decay}"
            )
        if self.tie_break not in ("first", "random") or self.budget_unit not in ("episodes", "steps"):
            raise ValueError(
                f"QLearningSettings: tie_break 'first'|'random', budget_unit 'episodes'|'steps'; got "
                f"{self.tie_break!r}, {self.budget_unit!r}"
            )
        if self.budget < 1 or self.eval_every < 1 or self.eval_every > self.budget:
            raise ValueError(
                f"QLearningSettings: expected 1 <= eval_every <= budget, got {self.eval_every}, {self.budget}"
            )
        if self.max_episode_steps < 1 or self.eval_tie_tol < 0:
            raise ValueError(
                "QLearningSettings: max_episode_steps must be >= 1 and eval_tie_tol >= 0, got "
                f"{self.max_episode_steps}, {self.eval_tie_tol}"
            )


@dataclass(frozen=True)
class Protocol:
    """Every choice that differs between the authors' Â* experiments and ours."""

    name: str
    without_rule: WithoutRule
    learner: LearnerSettings
    labels: LabelSettings
    qlearning: QLearningSettings
    eval_tie_tol: float
    """Greedy Â* and planned policies: uniform over actions within this of the maximum."""
    near_optimal_inclusive: bool
    """Near-optimal is ``scaled return ≥ 0.9`` (the authors') or ``> 0.9`` (ours, SPEC §5)."""
    fig10_pairs: int = 10_000
    """Preference pairs (absorbing transitions included) of the Â* Fig. 10 Q-learns on."""
    notes: tuple[str, ...] = field(default=(), compare=False)

    def with_name(self, name: str) -> Protocol:
        return replace(self, name=name)


PROJECT_LEARNER = LearnerSettings(learning_rate=0.05, n_steps=1000, select_best=True, init="zeros")
"""Our Â* learner as in the reported runs (:class:`rlhf.learners.AdvantageLearner`'s defaults then;
the default learning rate is 2.0 since the validation of docs/reproduction_advantage.md)."""
AUTHORS_LEARNER = LearnerSettings(
    learning_rate=2.0, n_steps=1000, select_best=False, init="uniform_fan_in", init_seed=0
)

PROJECT = Protocol(
    name="project",
    without_rule="from_absorbing",
    learner=PROJECT_LEARNER,
    labels=LabelSettings(round_decimals=None),
    qlearning=QLearningSettings(
        tie_break="random", budget_unit="steps", budget=100_000, eval_every=1000, eval_tie_tol=1e-6
    ),
    eval_tie_tol=1e-6,
    near_optimal_inclusive=False,
    fig10_pairs=10_000,
)

AUTHORS = Protocol(
    name="authors",
    without_rule="touches_terminal",
    learner=AUTHORS_LEARNER,
    labels=LabelSettings(round_decimals=2),
    qlearning=QLearningSettings(
        tie_break="first", budget_unit="episodes", budget=1600, eval_every=20, eval_tie_tol=0.0
    ),
    eval_tie_tol=0.0,
    near_optimal_inclusive=True,
    fig10_pairs=100_000,
    notes=(
        "terminal-entering table entries are trained and labels use the exact A* (the released code "
        "zeroes those features and drops the terminal reward from V*; not reproduced here)",
    ),
)

AUTHORS_RELEASED = replace(
    AUTHORS,
    name="authors-released",
    learner=replace(AUTHORS_LEARNER, train_terminal_entering=False),
    labels=LabelSettings(round_decimals=2, values="released"),
    notes=(
        "the released code's artefacts on top of the authors' protocol: zeroed terminal-entering "
        "features and V′ labels without the terminal reward; pairs are still drawn uniformly (not "
        "from an enumerated set of unique pairs)",
    ),
)
"""The authors' protocol with the released code's two artefacts (REFERENCE pitfalls 2–3)."""

PROTOCOLS: dict[str, Protocol] = {p.name: p for p in (PROJECT, AUTHORS, AUTHORS_RELEASED)}


def protocol_by_name(name: str) -> Protocol:
    """:data:`PROJECT` or :data:`AUTHORS` by name (one clear error otherwise)."""
    try:
        return PROTOCOLS[name]
    except KeyError:
        raise ValueError(f"protocol: expected one of {', '.join(PROTOCOLS)}, got {name!r}") from None


def near_optimal(
    scaled_returns: NDArray[np.float64], protocol: Protocol, threshold: float = 0.9
) -> NDArray[np.bool_]:
    """Near-optimal flags under the protocol's threshold rule (``≥`` or ``>`` ``threshold``)."""
    x = np.asarray(scaled_returns, dtype=np.float64)
    out = x >= threshold if protocol.near_optimal_inclusive else x > threshold
    return np.asarray(out, dtype=bool)


# --------------------------------------------------------------------------- the "without" rules


def touches_terminal(segments: Segments, terminal_mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """``(N,)``: whether a segment has a terminal ``s_t`` or ``s_{t+1}`` for some ``t`` (the authors'
    ``--dont_include_absorbing_transitions``: entering a terminal state counts, not only leaving it)."""
    term = np.asarray(terminal_mask, dtype=bool)
    return np.asarray(term[segments.states].any(axis=1), dtype=bool)


def authors_without_pairs(
    transition: object,
    n: int,
    rng: np.random.Generator,
    *,
    terminal_mask: NDArray[np.bool_],
    start_dist: NDArray[np.float64] | None = None,
    length: int = DEFAULT_SEGMENT_LENGTH,
    max_rounds: int = 1000,
) -> tuple[Segments, Segments]:
    """``n`` pairs none of whose segments touches a terminal state (:func:`touches_terminal`).

    Draws ``n`` pairs, deletes every pair in which either segment touches a terminal, then draws
    ``5 × n_deleted`` candidate pairs per round and keeps the first clean ones, in order, until ``n``
    are kept.

    Raises:
        ValueError: if ``max_rounds`` rounds do not find ``n`` clean pairs.
    """
    term = np.asarray(terminal_mask, dtype=bool)
    kept_first: list[Segments] = []
    kept_second: list[Segments] = []
    have, draw = 0, int(n)
    for _ in range(max_rounds):
        if have >= n:
            break
        first, second = sample_pairs(
            transition, draw, rng, length=length, start_dist=start_dist, terminal_mask=term
        )
        clean = np.flatnonzero(~(touches_terminal(first, term) | touches_terminal(second, term)))
        clean = clean[: n - have]
        kept_first.append(first[clean])
        kept_second.append(second[clean])
        have += clean.size
        draw = 5 * (n - have)
    if have < n:
        raise ValueError(
            f"authors_without_pairs: found only {have} of {n} pairs without terminal states in {max_rounds} rounds"
        )
    return Segments.concatenate(kept_first), Segments.concatenate(kept_second)


# --------------------------------------------------------------------------- datasets


def released_values(arrays: MDPArrays, stats: SegmentStatistics) -> NDArray[np.float64]:
    """``(S,)``: ``V′`` — the value of the maximum-entropy optimal policy of ``stats`` under the reward
    with the reward of every transition *into* a terminal state set to 0 (what the released code's
    successor features compute, REFERENCE A4)."""
    term = np.asarray(arrays.terminal_mask, dtype=bool)
    policy = max_entropy_optimal_policy(np.asarray(stats.advantages))
    reward = stats.reward.expected(drop_next=term)
    return policy_evaluation(arrays.transition, reward, policy, term, stats.gamma)


def _labels(
    arrays: MDPArrays,
    stats: SegmentStatistics,
    first: Segments,
    second: Segments,
    noise: str,
    settings: LabelSettings,
    rng: np.random.Generator,
) -> NDArray[np.float64]:
    if settings.values == "released":
        v = released_values(arrays, stats)
        score_a = stats.partial_return(first) + v[first.end_states] - v[first.start_states]
        score_b = stats.partial_return(second) + v[second.end_states] - v[second.start_states]
    else:
        score_a, score_b = -stats.regret(first), -stats.regret(second)
    if noise == "stochastic":
        p = boltzmann_probability(score_a - score_b)
        return (rng.random(p.shape[0]) < p).astype(np.float64)
    if settings.round_decimals is None:
        return noiseless_labels(score_a, score_b)
    ra, rb = np.round(score_a, settings.round_decimals), np.round(score_b, settings.round_decimals)
    return np.where(ra > rb, 1.0, np.where(ra < rb, 0.0, 0.5))


def make_protocol_dataset(
    mdp: TabularMDP | MDPArrays,
    n_pairs: int,
    rng: np.random.Generator,
    *,
    noise: Literal["noiseless", "stochastic"],
    include_absorbing: bool,
    protocol: Protocol,
    gamma: float = 0.999,
    length: int = DEFAULT_SEGMENT_LENGTH,
) -> PreferenceDataset:
    """``n_pairs`` regret-labelled pairs (uniform starts and actions) under ``protocol``'s rules.

    ``include_absorbing=False`` applies the protocol's :data:`WithoutRule`; labels follow its
    :class:`LabelSettings` (stochastic labels: one Boltzmann draw at β = 1 on the exact regret).
    """
    if noise not in ("noiseless", "stochastic"):
        raise ValueError(f"noise: expected 'noiseless' or 'stochastic', got {noise!r}")
    arrays = as_tabular_mdp(mdp)
    term = np.asarray(arrays.terminal_mask, dtype=bool)
    stats = SegmentStatistics.from_mdp(arrays, None, gamma)
    RegretLabeler(stats.advantages)  # validates A* <= 0
    if include_absorbing or protocol.without_rule == "from_absorbing":
        first, second = sample_pairs(
            arrays.transition,
            n_pairs,
            rng,
            length=length,
            start_dist=arrays.initial_state_dist,
            terminal_mask=term,
            exclude_absorbing=not include_absorbing,
        )
    else:
        first, second = authors_without_pairs(
            arrays.transition,
            n_pairs,
            rng,
            terminal_mask=term,
            start_dist=arrays.initial_state_dist,
            length=length,
        )
    labels = _labels(arrays, stats, first, second, noise, protocol.labels, rng)
    metadata = {
        "source": "synthetic",
        "label_model": "regret",
        "noise": noise,
        "gamma": float(gamma),
        "length": int(length),
        "include_absorbing": bool(include_absorbing),
        "without_rule": protocol.without_rule,
        "round_decimals": protocol.labels.round_decimals,
        "label_values": protocol.labels.values,
    }
    return PreferenceDataset(first, second, labels, metadata)


# --------------------------------------------------------------------------- the Â* learner


def authors_initial_table(n_states: int, n_actions: int, seed: int) -> NDArray[np.float64]:
    """``(S, A)``: ``U(−b, b)`` with ``b = 1/√(S·A)``, drawn in float32 from ``torch.Generator().manual_seed(seed)``.

    The distribution of torch's ``Linear(S·A, 1)`` default initialisation, which the authors' learner
    uses on one-hot ``(s, a)`` inputs after ``torch.manual_seed(0)``.
    """
    if n_states < 1 or n_actions < 1:
        raise ValueError(f"authors_initial_table: expected S, A >= 1, got {n_states}, {n_actions}")
    gen = torch.Generator().manual_seed(int(seed))
    bound = 1.0 / float(np.sqrt(n_states * n_actions))
    t = torch.empty(n_states * n_actions, dtype=torch.float32).uniform_(-bound, bound, generator=gen)
    return t.numpy().astype(np.float64).reshape(n_states, n_actions)


def without_terminal_entering(segments: Segments, terminal_mask: NDArray[np.bool_]) -> Segments:
    """The segments as the Â* table scores them when terminal-entering transitions carry no feature:
    each transition ``(s_t, a_t) → s_{t+1}`` with ``s_{t+1}`` terminal (and ``s_t`` not) gets
    ``s_t := s_{t+1}``, so it reads as a transition from the absorbing state (score 0).

    Only the score of that transition changes (a tabular score reads ``(s_t, a_t)`` and whether
    ``s_t`` is terminal); the result is scoring input, not a trajectory of the MDP.
    """
    term = np.asarray(terminal_mask, dtype=bool)
    states = np.array(segments.states)
    s, s2 = states[:, :-1], states[:, 1:]
    entering = ~term[s] & term[s2]
    states[:, :-1] = np.where(entering, s2, s)
    return Segments(states, segments.actions)


def learn_advantage(
    mdp: TabularMDP | MDPArrays,
    dataset: PreferenceDataset,
    settings: LearnerSettings,
    *,
    seed: int,
    device: str = "cpu",
) -> tuple[NDArray[np.float64], dict[str, float]]:
    """Fit Â* with :class:`rlhf.learners.AdvantageLearner` under ``settings``.

    Entries of transitions into terminal states are trained; rows of absorbing states are fixed at 0.

    Returns:
        ``(table (S, A), {"final_loss", "best_loss"})``.
    """
    from rlhf.learners import AdvantageLearner

    arrays = as_tabular_mdp(mdp)
    s_count, a_count = arrays.expected_features.shape[:2]
    init = None
    if settings.init == "uniform_fan_in":
        init_seed = seed if settings.init_seed is None else settings.init_seed
        init = authors_initial_table(s_count, a_count, init_seed)
    learner = AdvantageLearner(
        arrays,
        seed=int(seed) % (2**31),
        n_steps=settings.n_steps,
        learning_rate=settings.learning_rate,
        select_best=settings.select_best,
        init_params=init,
        device=device,
    )
    if not settings.train_terminal_entering:
        term = np.asarray(arrays.terminal_mask, dtype=bool)
        dataset = PreferenceDataset(
            without_terminal_entering(dataset.first, term),
            without_terminal_entering(dataset.second, term),
            dataset.labels,
            dataset.metadata,
        )
    learner.learn(dataset)
    final = float(learner.loss(dataset))
    best = learner.best_loss_
    info = {"final_loss": final, "best_loss": float(best) if best is not None else final}
    return np.asarray(learner.advantage_table, dtype=np.float64), info
