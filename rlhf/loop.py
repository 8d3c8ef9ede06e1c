"""An online preference loop (issue 11): act, cut segments, choose queries, ask, learn, repeat.

:class:`OnlineLoop` has Stable-Baselines3's shape (``learn(total_queries, callback) -> self``, an SB3
``Logger``, ``num_timesteps``). Each round ``i`` of a query schedule (:func:`query_schedule`):

1. **rollouts**: the agent's current behaviour (uniformly random in round 0), with ε exploration,
   gives ``oversampling × n_i`` candidate pairs (:func:`rlhf.rollouts.collect_pairs`: the
   fragmenter, same-start pairs where the env allows it);
2. **selection**: a :class:`~rlhf.queries.QuerySelector` keeps ``n_i`` of them, scoring them with the
   reward model (a :class:`~rlhf.queries.PairScorer`); round 0 selects uniformly unless
   ``active_first_round`` (the model has seen no label yet);
3. **labels**: the teacher (:class:`rlhf.teachers.Teacher`) labels them; the labels are written to
   the run folder at once (``labels/round_NNNN.npz``, temp file + rename) together with a digest of
   the pairs they belong to;
4. **learning**: the reward model is updated on every pair labelled so far, warm-started from its
   current parameters (:class:`OnlineRewardModel`);
5. **agent**: the agent improves on the current learned reward (:class:`ImprovableAgent`); its
   behaviour is evaluated under the true reward (``evaluate``) for the learning curve.

**Resume.** Everything random comes from ``seed``: round ``i`` draws from
``default_rng([seed, i, 0])`` and its teacher from ``default_rng([seed, i, 1])``. A loop started on a
run folder that already holds rounds replays them — same rollouts, same selection, same updates —
with the stored labels instead of the teacher, after checking that each round's pairs are
byte-for-byte those the labels were given for. So a killed loop continues where it stopped, never
asks the teacher again about a labelled pair, and ends exactly as an uninterrupted run with the
same seed. (Replaying recomputes the learning; labels are the expensive part.)

Plug-in points are Protocols, so neural learners and any SB3 algorithm fit: :class:`OnlineRewardModel`
("a learner that can be warm-started and updated on a growing dataset", and scores candidate pairs)
and :class:`ImprovableAgent` ("an agent that can be improved for some steps and acts"). For tabular
MDPs, :mod:`rlhf.online_tabular`: ``TabularEnsemble`` (``k`` bootstrapped learners of
:mod:`rlhf.learners`), ``GreedyAgent`` (greedy Â*; planning on r̂ is greedy on ``A*_r̂``) and ``SB3Agent``.
"""

from __future__ import annotations

import hashlib
import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import HumanOutputFormat, KVWriter, Logger

from rlhf.callbacks import CallbackLike, init_callback
from rlhf.io import read_json, read_npz, write_json, write_npz
from rlhf.queries import PairScorer, QuerySelector, UniformSelector
from rlhf.rollouts import Pairing, PolicyPredictor, RolloutPreferences, RolloutSegments, collect_pairs
from rlhf.teachers import Teacher

__all__ = [
    "LOOP_FORMAT_VERSION",
    "SCHEDULES",
    "ImprovableAgent",
    "OnlineLoop",
    "OnlineRewardModel",
    "QuerySchedule",
    "RoundRecord",
    "TabularBelief",
    "pairs_digest",
    "query_schedule",
]

QuerySchedule = Literal["constant", "hyperbolic"]
SCHEDULES: tuple[str, ...] = ("constant", "hyperbolic")
LOOP_FORMAT = "rlhf.online_loop"
LOOP_FORMAT_VERSION = 1
LoopCallback = CallbackLike


# --------------------------------------------------------------------------- protocols


@runtime_checkable
class OnlineRewardModel(PairScorer, Protocol):
    """A reward model the loop can warm-start on a growing dataset and ask about candidate pairs."""

    def update(self, preferences: RolloutPreferences, rng: np.random.Generator, first_round: bool) -> None:
        """Continue fitting from the current parameters on all pairs labelled so far."""
        ...


@runtime_checkable
class TabularBelief(Protocol):
    """A reward model with a tabular reading: what the tabular agents act on."""

    def reward_table(self) -> NDArray[np.float64]:
        """``(S, A)``: the reward the model believes in (r̂, or Â* for an advantage learner)."""
        ...

    def advantage_table(self) -> NDArray[np.float64]:
        """``(S, A)``: the optimal advantage the model believes in (``A*_r̂``, or Â*)."""
        ...


@runtime_checkable
class ImprovableAgent(Protocol):
    """An agent that can be improved on the current learned reward and produces behaviour."""

    def improve(self, model: OnlineRewardModel, n_steps: int) -> None:
        """Improve for ``n_steps`` env steps (0: only re-read the model, e.g. re-plan)."""
        ...

    def policy(self) -> PolicyPredictor:
        """The current behaviour (SB3's ``predict``)."""
        ...


# --------------------------------------------------------------------------- schedule


def query_schedule(
    total: int, n_rounds: int, schedule: QuerySchedule = "hyperbolic", initial_fraction: float = 0.25
) -> list[int]:
    """Queries per round, summing to ``total``: ``initial_fraction`` of them in round 0 (asked about
    the random agent's segments, as imitation's ``initial_comparison_frac``), the rest over rounds
    ``1 … n_rounds − 1`` in proportion to ``w(t) = 1`` (``"constant"``) or ``1 / (1 + t)``
    (``"hyperbolic"``, front-loaded) at ``t = 0 … 1``, rounded by largest remainders.
    """
    if isinstance(total, bool) or not isinstance(total, (int, np.integer)) or total < 1:
        raise ValueError(f"total_queries: expected an integer >= 1, got {total!r}")
    if isinstance(n_rounds, bool) or not isinstance(n_rounds, (int, np.integer)) or n_rounds < 1:
        raise ValueError(f"n_rounds: expected an integer >= 1, got {n_rounds!r}")
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule: expected one of {SCHEDULES}, got {schedule!r}")
    if not 0.0 <= initial_fraction <= 1.0:
        raise ValueError(f"initial_fraction: expected a fraction in [0, 1], got {initial_fraction!r}")
    if n_rounds == 1:
        return [int(total)]
    first = math.floor(initial_fraction * total)
    t = np.linspace(0.0, 1.0, n_rounds - 1)
    w = np.ones_like(t) if schedule == "constant" else 1.0 / (1.0 + t)
    share = w / w.sum() * (total - first)
    counts = np.floor(share).astype(np.int64)
    order = np.argsort(-(share - counts), kind="stable")
    counts[order[: int(total - first - counts.sum())]] += 1
    return [first, *counts.tolist()]


# --------------------------------------------------------------------------- the loop


@dataclass(frozen=True)
class RoundRecord:
    """What one round did (times in seconds: ``*_seconds`` this process's wall clock, ``*_cpu_seconds``
    its CPU time)."""

    round: int
    queries_asked: int
    queries_used: int
    """Cumulative queries asked of the teacher (skipped ones included)."""
    n_labelled: int
    """Cumulative pairs with a label (skipped ones excluded)."""
    replayed: bool
    """The labels came from the run folder (resume), not from the teacher."""
    true_return: float | None
    collect_seconds: float
    select_seconds: float
    update_seconds: float
    agent_seconds: float
    select_cpu_seconds: float = 0.0
    """CPU time of this process (``time.process_time``, all its threads) in selection."""
    update_cpu_seconds: float = 0.0
    agent_cpu_seconds: float = 0.0


def pairs_digest(first: RolloutSegments, second: RolloutSegments) -> str:
    """SHA-256 of the pairs' states, observations, actions and absorbing masks (what labels refer to)."""
    h = hashlib.sha256()
    for seg in (first, second):
        for arr in (seg.observations, seg.actions, seg.absorbing, seg.states):
            if arr is not None:
                a = np.ascontiguousarray(arr)
                h.update(f"{a.dtype.str}{a.shape}".encode())
                h.update(a.tobytes())
    return h.hexdigest()


def _silent_logger(verbose: int) -> Logger:
    formats: list[KVWriter] = [HumanOutputFormat(sys.stdout)] if verbose >= 1 else []
    return Logger(folder=None, output_formats=formats)


class OnlineLoop:
    """The online loop (module docstring).

    Args:
        env: the env the agent acts in (``Discrete`` actions; same-start pairs where it allows them).
        teacher: a :class:`~rlhf.teachers.Teacher` (labels ``P(first ≻ second)``, NaN = skipped).
        model: an :class:`OnlineRewardModel`.
        agent: an :class:`ImprovableAgent`.
        selector: a :class:`~rlhf.queries.QuerySelector`.
        active_first_round: also use ``selector`` in round 0; by default round 0's queries are chosen
            uniformly (the model has seen no label yet, so an ensemble's disagreement there reflects
            only its random initialisation; imitation's initial comparisons are random too).
        n_rounds: rounds of the schedule (round 0 included).
        schedule, initial_fraction: see :func:`query_schedule`.
        oversampling: candidate pairs per query.
        segment_length: L.
        epsilon: exploration of the agent's rollouts (probability of a uniform action).
        agent_steps: env steps of agent training per round (0 for planning agents).
        pairing: as :func:`rlhf.rollouts.collect_pairs`.
        evaluate: ``policy -> true return`` after each round (the learning curve), or None.
        run_dir: the folder labels are kept in (resume); None keeps nothing.
        seed: the one seed of the loop's own randomness.
        settings: JSON-able description stored in ``run_dir/loop.json`` and checked on resume.
        logger, verbose: an SB3 ``Logger``; 1 prints each round when no logger is given.
    """

    def __init__(
        self,
        env: Any,
        teacher: Teacher,
        model: OnlineRewardModel,
        agent: ImprovableAgent,
        selector: QuerySelector,
        *,
        n_rounds: int = 10,
        schedule: QuerySchedule = "hyperbolic",
        initial_fraction: float = 0.25,
        oversampling: int = 4,
        segment_length: int = 3,
        epsilon: float = 0.3,
        agent_steps: int = 0,
        pairing: Pairing = "auto",
        active_first_round: bool = False,
        evaluate: Callable[[PolicyPredictor], float] | None = None,
        run_dir: str | Path | None = None,
        seed: int = 0,
        settings: Mapping[str, Any] | None = None,
        logger: Logger | None = None,
        verbose: int = 0,
    ) -> None:
        for obj, proto, name in (
            (teacher, Teacher, "teacher"),
            (model, OnlineRewardModel, "model"),
            (agent, ImprovableAgent, "agent"),
            (selector, QuerySelector, "selector"),
        ):
            if not isinstance(obj, proto):
                raise TypeError(f"{name}: {type(obj).__name__} does not meet {proto.__name__}")
        if oversampling < 1 or agent_steps < 0 or segment_length < 1:
            raise ValueError(
                f"oversampling >= 1, agent_steps >= 0 and segment_length >= 1 expected, got "
                f"{oversampling}, {agent_steps}, {segment_length}"
            )
        self.env, self.teacher, self.model, self.agent, self.selector = env, teacher, model, agent, selector
        self.n_rounds, self.schedule, self.initial_fraction = int(n_rounds), schedule, float(initial_fraction)
        self.oversampling, self.segment_length = int(oversampling), int(segment_length)
        self.epsilon, self.agent_steps, self.pairing = float(epsilon), int(agent_steps), pairing
        self.evaluate = evaluate
        self.active_first_round = bool(active_first_round)
        self.run_dir = None if run_dir is None else Path(run_dir)
        self.seed = int(seed)
        self.settings = dict(settings or {})
        self._logger = logger if logger is not None else _silent_logger(verbose)
        self.history: list[RoundRecord] = []
        self.preferences: RolloutPreferences | None = None
        self.num_timesteps = 0
        self.teacher_calls = 0
        self.teacher_pairs = 0
        self._parts: list[RolloutPreferences] = []

    # ----------------------------------------------------------------- SB3 plumbing
    @property
    def logger(self) -> Logger:
        return self._logger

    def set_logger(self, logger: Logger) -> None:
        self._logger = logger

    def get_env(self) -> None:
        return None

    def _init_callback(self, callback: LoopCallback) -> BaseCallback | None:
        return init_callback(self, callback)

    @property
    def curve(self) -> list[tuple[int, float]]:
        """``[(queries_used, true_return), ...]`` after each evaluated round."""
        return [(r.queries_used, r.true_return) for r in self.history if r.true_return is not None]

    # ----------------------------------------------------------------- run folder
    def _loop_config(self, total: int) -> dict[str, Any]:
        return {
            "total_queries": int(total),
            "n_rounds": self.n_rounds,
            "schedule": self.schedule,
            "initial_fraction": self.initial_fraction,
            "oversampling": self.oversampling,
            "segment_length": self.segment_length,
            "epsilon": self.epsilon,
            "agent_steps": self.agent_steps,
            "pairing": self.pairing,
            "seed": self.seed,
            "selector": self.selector.name,
            "active_first_round": self.active_first_round,
            **self.settings,
        }

    def _claim(self, total: int) -> None:
        if self.run_dir is None:
            return
        path = self.run_dir / "loop.json"
        config = json_roundtrip(self._loop_config(total))
        if path.is_file():
            stored = read_json(path)
            old = stored.get("settings") if isinstance(stored, dict) else None
            if (
                not isinstance(stored, dict)
                or stored.get("format") != LOOP_FORMAT
                or not isinstance(old, dict)
            ):
                raise ValueError(f"{path}: not an online loop's record; use another run folder")
            if old != config:
                diff = sorted(k for k in set(old) | set(config) if old.get(k) != config.get(k))
                raise ValueError(
                    f"{path}: holds a loop run with other settings (differing: {diff}); use another folder"
                )
            return
        self.run_dir.mkdir(parents=True, exist_ok=True)
        write_json(path, {"format": LOOP_FORMAT, "format_version": LOOP_FORMAT_VERSION, "settings": config})

    def _label_path(self, i: int) -> Path | None:
        return None if self.run_dir is None else self.run_dir / "labels" / f"round_{i:04d}.npz"

    def _stored_labels(self, i: int, digest: str, n: int) -> NDArray[np.float64] | None:
        path = self._label_path(i)
        if path is None or not path.is_file():
            return None
        arrays = read_npz(path)
        labels, stored = arrays.get("labels"), arrays.get("digest")
        if labels is None or stored is None or labels.shape != (n,) or stored.shape != (1,):
            raise ValueError(f"{path}: not the labels of round {i} ({n} pairs); use another run folder")
        if str(stored[0]) != digest:
            raise ValueError(
                f"{path}: the stored labels were given for other pairs than this run's round {i} "
                "(other settings or another version); use another run folder"
            )
        return np.asarray(labels, dtype=np.float64)

    def _ask(
        self, i: int, first: RolloutSegments, second: RolloutSegments
    ) -> tuple[NDArray[np.float64], bool]:
        digest = pairs_digest(first, second)
        stored = self._stored_labels(i, digest, len(first))
        if stored is not None:
            return stored, True
        labels = np.asarray(self.teacher(first, second, np.random.default_rng([self.seed, i, 1])), np.float64)
        self.teacher_calls += 1
        self.teacher_pairs += len(first)
        if labels.shape != (len(first),):
            raise ValueError(f"teacher: gave labels of shape {labels.shape}, expected ({len(first)},)")
        path = self._label_path(i)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            write_npz(path, labels=labels, digest=np.array([digest]), round=np.array(i, dtype=np.int64))
        return labels, False

    # ----------------------------------------------------------------- learning
    def learn(self, total_queries: int, callback: LoopCallback = None) -> OnlineLoop:
        """Run the rounds of ``query_schedule(total_queries, ...)`` (replaying stored ones); returns self.

        A callback's ``_on_step`` runs after each round (``locals`` hold ``self`` and ``record``);
        returning ``False`` stops the loop (what is labelled is kept).
        """
        if self.history:
            raise RuntimeError("OnlineLoop.learn: runs once per loop object; build a new loop to resume")
        plan = query_schedule(total_queries, self.n_rounds, self.schedule, self.initial_fraction)
        self._claim(int(total_queries))
        cb = self._init_callback(callback)
        if cb is not None:
            cb.on_training_start({"self": self}, {})
        for i, n_i in enumerate(plan):
            record = self._round(i, n_i)
            self.history.append(record)
            self._record(record)
            if cb is not None:
                cb.update_locals({"self": self, "record": record})
                if cb.on_step() is False:
                    break
        if cb is not None:
            cb.on_training_end()
        return self

    def _round(self, i: int, n_i: int) -> RoundRecord:
        rng = np.random.default_rng([self.seed, i, 0])
        c = [time.process_time()]
        t0 = time.perf_counter()
        policy = None if i == 0 else self.agent.policy()
        first, second = collect_pairs(
            self.env,
            policy,
            n_i * self.oversampling,
            rng,
            length=self.segment_length,
            pairing=self.pairing,
            epsilon=0.0 if policy is None else self.epsilon,
        )
        t1 = time.perf_counter()
        c.append(time.process_time())
        selector = self.selector if i > 0 or self.active_first_round else UniformSelector()
        idx = selector.select(first, second, n_i, rng, self.model) if n_i else np.zeros(0, np.int64)
        q1, q2 = first[idx], second[idx]
        t2 = time.perf_counter()
        c.append(time.process_time())
        labels, replayed = self._ask(i, q1, q2)
        keep = ~np.isnan(labels)
        self._parts.append(RolloutPreferences(q1[keep], q2[keep], labels[keep]))
        self.num_timesteps += len(idx)
        t3 = time.perf_counter()
        c.append(time.process_time())
        self.preferences = _join(self._parts)
        if self.run_dir is not None and len(self.preferences):
            self.preferences.save(self.run_dir / "preferences.npz")
        self.model.update(self.preferences, rng, first_round=i == 0)
        t4 = time.perf_counter()
        c.append(time.process_time())
        self.agent.improve(self.model, self.agent_steps)
        t5 = time.perf_counter()
        c.append(time.process_time())
        value = None if self.evaluate is None else float(self.evaluate(self.agent.policy()))
        return RoundRecord(
            i, len(idx), self.num_timesteps, len(self.preferences), replayed, value,
            t1 - t0, t2 - t1, t4 - t3, t5 - t4, c[2] - c[1], c[4] - c[3], c[5] - c[4],
        )  # fmt: skip

    def _record(self, r: RoundRecord) -> None:
        log = self._logger
        log.record("loop/round", r.round)
        log.record("loop/queries_used", r.queries_used)
        log.record("loop/n_labelled", r.n_labelled)
        log.record("loop/replayed", int(r.replayed), exclude="tensorboard")
        if r.true_return is not None:
            log.record("eval/true_return", r.true_return)
        for key in ("collect", "select", "update", "agent"):
            log.record(f"time/{key}_seconds", getattr(r, f"{key}_seconds"))
        for key in ("select", "update", "agent"):
            log.record(f"time/{key}_cpu_seconds", getattr(r, f"{key}_cpu_seconds"))
        log.dump(step=r.queries_used)

    def records(self) -> list[dict[str, Any]]:
        """The round records as JSON-able dicts."""
        return [asdict(r) for r in self.history]


def _join(parts: Sequence[RolloutPreferences]) -> RolloutPreferences:
    nonempty = [p for p in parts if len(p)] or list(parts[:1])
    first = RolloutSegments.concatenate([p.first for p in nonempty])
    second = RolloutSegments.concatenate([p.second for p in nonempty])
    return RolloutPreferences(first, second, np.concatenate([p.labels for p in nonempty]))


def json_roundtrip(value: Mapping[str, Any]) -> dict[str, Any]:
    """``value`` as JSON would give it back (tuples → lists), to compare with a stored record."""
    import json

    try:
        out: dict[str, Any] = json.loads(json.dumps(dict(value), allow_nan=False))
    except (TypeError, ValueError) as e:
        raise ValueError(f"settings: must be JSON-able ({e})") from None
    return out
