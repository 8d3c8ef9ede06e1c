"""Synthetic teachers for rollout segments, with BPref-style irrationalities (thesis Eqs. 2, 5, 6, 8).

A teacher labels pairs of :class:`~rlhf.rollouts.RolloutSegments`: ``teacher(first, second) -> labels``
with ``labels[i] = P(first_i ≻ second_i)`` in ``{0, 0.5, 1}`` (or ``{0, 1}`` when stochastic), and
**NaN for a pair the teacher skipped** (:func:`label_pairs` drops those and counts them). Both models
score a segment by a sum over its transitions of a per-transition quantity ``g`` (Eq. 8):

* :class:`PartialReturnTeacher`: ``g = r``, the env's reward of each transition (Eq. 2);
* :class:`RegretTeacher`: ``g = A*(s_t, a_t)``, from an :class:`AdvantageOracle`, so the score is
  ``−regret(σ) = Σ_t A*(s_t, a_t)`` (Eq. 5) and ``P(σ1 ≻ σ2) = logistic(β (regret(σ2) − regret(σ1)))``
  (Eq. 6). Oracles: :class:`TabularAdvantageOracle` (exact ``A*`` by value iteration where the MDP is
  known, e.g. the delivery domain) and :class:`DQNAdvantageOracle` (``A*(s, a) ≈ Q(s, a) − max_a' Q(s, a')``
  of an SB3 DQN agent trained once on the true reward and cached in a run folder,
  :func:`train_dqn_oracle`).

Absorbing-state transitions contribute 0 to both (zero reward; A* = 0).

**Irrationalities** (Lee et al. 2021, "B-Pref"; their scripted teacher's parameters, applied in its
order; each composes with either model):

1. ``skip_threshold`` *t*: a pair is **skipped** (label NaN) when ``max(S1, S2) ≤ t`` for the
   undiscounted scores ``S = Σ_t g_t``: neither segment is good enough to judge (B-Pref's rule; it
   sets *t* = ε_skip × the average return of a segment). For the regret model scores are ≤ 0, so *t*
   is negative: a pair is skipped when both segments have regret ≥ −t. ``None`` (default): no skips.
2. ``equal_threshold`` *e*: the label is 0.5 ("equally preferable") when ``|S1 − S2| < e``
   (undiscounted; applied last, so it overrides a mistake). Default 0: off.
3. ``myopic_gamma`` γ_m: the preference compares ``Σ_t γ_m^(L−1−t) g_t``: the last transition has
   weight 1 and earlier ones less (a teacher who remembers the end best). Default 1: off.
4. ``noise``: ``"noiseless"`` (the sign rule, ties → 0.5, see
   :func:`rlhf.labelers.noiseless_labels`) or ``"stochastic"`` (Bernoulli of ``logistic(β Δ)``).
5. ``mistake_rate`` ε: each label is flipped (``1 − label``) with probability ε. Default 0.

Every random choice comes from an explicit ``numpy.random.Generator`` (the call's ``rng``, else the
teacher's): first the Boltzmann uniforms, then the mistake uniforms, one per pair each, so the
stochastic labels of a teacher without irrationalities equal :class:`rlhf.labelers.RegretLabeler`'s
for the same generator state.

Modules: :mod:`~rlhf.teachers.oracles` (the oracle Protocol, exact ``A*``), :mod:`~rlhf.teachers.dqn`
(the DQN oracle and its cached training), :mod:`~rlhf.teachers.synthetic` (the teachers and
:func:`label_pairs`), :mod:`~rlhf.teachers.queue` (:class:`QueueTeacher`: people answer through a
:class:`PreferenceQueue`). Every public name is importable from ``rlhf.teachers``.
"""

from __future__ import annotations

from rlhf.teachers.dqn import (
    DQN_HYPERPARAMETERS,
    ORACLE_FORMAT,
    ORACLE_FORMAT_VERSION,
    DQNAdvantageOracle,
    train_dqn_oracle,
)
from rlhf.teachers.oracles import AdvantageOracle, TabularAdvantageOracle
from rlhf.teachers.queue import BatchAnswers, PreferenceQueue, QueueTeacher
from rlhf.teachers.synthetic import PartialReturnTeacher, RegretTeacher, Teacher, TeacherModel, label_pairs

__all__ = [
    "DQN_HYPERPARAMETERS",
    "ORACLE_FORMAT",
    "ORACLE_FORMAT_VERSION",
    "AdvantageOracle",
    "BatchAnswers",
    "DQNAdvantageOracle",
    "PartialReturnTeacher",
    "PreferenceQueue",
    "QueueTeacher",
    "RegretTeacher",
    "TabularAdvantageOracle",
    "Teacher",
    "TeacherModel",
    "label_pairs",
    "train_dqn_oracle",
]
