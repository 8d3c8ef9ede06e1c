"""A teacher that asks people: the loop's pending queries go to a queue, the answers come back.

:class:`QueueTeacher` is a :class:`~rlhf.teachers.Teacher` for the online loop
(:class:`rlhf.loop.OnlineLoop`) whose labels come from whoever answers the queries of a
:class:`PreferenceQueue` — e.g. the participants of the elicitation app (``elicitation.queue.StudyQueue``,
``train.py elicit --queue``). This module is domain-free: it knows segments and labels, not boards,
web pages or databases.

One call labels one round:

1. the round's pairs are **posted** to the queue as one batch, named by the SHA-256 digest of the pairs
   (:func:`rlhf.loop.pairs_digest`; posting the same batch again is a no-op, so a restarted loop finds
   the batch and its answers instead of asking again);
2. the teacher **polls** the batch's answers every ``poll_s`` seconds until
   * every pair is answered, or
   * the fraction of answered pairs reaches ``proceed_at`` (an explicit setting; 1 = all), or
   * ``timeout_s`` seconds have passed since the batch was first posted (``None``: wait for ever);
3. it **closes** the batch — the queue stops serving it and refuses later answers — and returns the
   labels read in the same step (atomically with closing): ``P(first ≻ second)``, the mean of the
   pair's answers, and **NaN for a pair nobody answered** (or answered only "can't tell"): the loop
   counts those as asked, not labelled, and proceeds without them.

A batch that is already closed (the loop was killed after closing it, before writing its labels) is
answered at once from the queue, with the same labels. A loop killed while waiting leaves its batch
open: the queue keeps serving its unanswered pairs, and the restarted loop picks the batch up where it
was (the timeout still counts from the first posting).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from rlhf.rollouts import RolloutSegments

__all__ = ["BatchAnswers", "PreferenceQueue", "QueueTeacher", "enough_answers"]


@dataclass(frozen=True, eq=False)
class BatchAnswers:
    """The state of one posted batch of ``N`` pairs."""

    labels: NDArray[np.float64]
    """``(N,)``: ``P(first ≻ second)`` from the answers so far (their mean); NaN where there is none
    (not answered yet, or only "can't tell")."""
    answered: NDArray[np.bool_]
    """``(N,)``: at least one answer was given (a "can't tell" included)."""
    posted_at: float
    """When the batch was first posted (seconds since the epoch)."""
    closed: bool
    """The batch no longer takes answers."""

    def __post_init__(self) -> None:
        labels = np.asarray(self.labels, dtype=np.float64)
        answered = np.asarray(self.answered, dtype=bool)
        if labels.ndim != 1 or answered.shape != labels.shape:
            raise ValueError(
                f"BatchAnswers: labels {labels.shape} and answered {answered.shape} must be (N,)"
            )
        ok = np.isnan(labels) | ((labels >= 0) & (labels <= 1))
        if not ok.all():
            raise ValueError(f"BatchAnswers: labels must be in [0, 1] or NaN, got {labels[~ok][0]!r}")
        if (~np.isnan(labels) & ~answered).any():
            raise ValueError("BatchAnswers: a pair has a label but is not marked answered")
        object.__setattr__(self, "labels", labels)
        object.__setattr__(self, "answered", answered)

    @property
    def fraction_answered(self) -> float:
        """Answered pairs / pairs (1 for an empty batch)."""
        return float(self.answered.mean()) if self.answered.size else 1.0


@runtime_checkable
class PreferenceQueue(Protocol):
    """Where pending queries wait for answers (e.g. a study database the elicitation app serves)."""

    def post(self, batch_id: str, first: RolloutSegments, second: RolloutSegments) -> None:
        """Make pairs ``(first[i], second[i])`` answerable as batch ``batch_id``.

        Posting a batch that is already there (the same id and the same pairs) changes nothing.

        Raises:
            ValueError: the pairs cannot be served (one line), or ``batch_id`` holds other pairs.
        """
        ...

    def answers(self, batch_id: str) -> BatchAnswers:
        """The batch's answers so far (``KeyError`` for a batch never posted)."""
        ...

    def close(self, batch_id: str) -> BatchAnswers:
        """Stop serving the batch and refuse later answers; its answers as of closing (one atomic step).
        Closing a closed batch returns the same answers."""
        ...


def enough_answers(state: BatchAnswers, now: float, proceed_at: float, timeout_s: float | None) -> bool:
    """Whether the loop may go on: the batch is closed, ``proceed_at`` of it is answered, or
    ``timeout_s`` has passed since it was posted."""
    if state.closed or state.fraction_answered >= proceed_at:
        return True
    return timeout_s is not None and now >= state.posted_at + timeout_s


@dataclass(frozen=True, eq=False)
class QueueTeacher:
    """Labels from a :class:`PreferenceQueue` (module docstring): post, wait, close, return.

    Args:
        queue: the queue.
        timeout_s: seconds after a batch's first posting after which the loop proceeds with the answers
            it has (``None``: wait until ``proceed_at`` is reached).
        proceed_at: fraction of a round's pairs that must be answered to proceed before the timeout
            (``(0, 1]``; 1 = every pair).
        poll_s: seconds between two looks at the queue.
        progress: called with a one-line status whenever the number of answers changes.
        clock, sleep: the wall clock and the pause (replaceable in tests).
    """

    queue: PreferenceQueue
    timeout_s: float | None = None
    proceed_at: float = 1.0
    poll_s: float = 1.0
    progress: Callable[[str], None] | None = None
    clock: Callable[[], float] = field(default=time.time, repr=False)
    sleep: Callable[[float], None] = field(default=time.sleep, repr=False)

    def __post_init__(self) -> None:
        if not isinstance(self.queue, PreferenceQueue):
            raise TypeError(f"QueueTeacher: queue {type(self.queue).__name__} does not meet PreferenceQueue")
        if self.timeout_s is not None and not (math.isfinite(self.timeout_s) and self.timeout_s >= 0):
            raise ValueError(
                f"QueueTeacher: timeout_s must be a number of seconds >= 0 or None, got {self.timeout_s!r}"
            )
        if not (isinstance(self.proceed_at, (int, float)) and 0.0 < self.proceed_at <= 1.0):
            raise ValueError(
                f"QueueTeacher: proceed_at must be a fraction in (0, 1], got {self.proceed_at!r}"
            )
        if not (math.isfinite(self.poll_s) and self.poll_s > 0):
            raise ValueError(f"QueueTeacher: poll_s must be a number of seconds > 0, got {self.poll_s!r}")

    def __call__(
        self, first: RolloutSegments, second: RolloutSegments, rng: np.random.Generator | None = None
    ) -> NDArray[np.float64]:
        """Post the pairs, wait for answers as the settings say, close the batch; labels (NaN = none)."""
        from rlhf.loop import pairs_digest  # rlhf.loop imports rlhf.teachers: import at call time

        if len(first) != len(second):
            raise ValueError(f"QueueTeacher: {len(first)} first segments but {len(second)} second ones")
        if len(first) == 0:
            return np.zeros(0, dtype=np.float64)
        batch = pairs_digest(first, second)
        self.queue.post(batch, first, second)
        state = self.queue.answers(batch)
        seen = -1
        while not enough_answers(state, self.clock(), self.proceed_at, self.timeout_s):
            seen = self._report(batch, state, seen)
            self.sleep(self.poll_s)
            state = self.queue.answers(batch)
        if not state.closed:
            state = self.queue.close(batch)
        self._report(batch, state, seen, final=True)
        if state.labels.shape != (len(first),):
            raise ValueError(
                f"queue: batch {batch[:12]} gave {state.labels.shape[0]} labels for {len(first)} pairs"
            )
        return state.labels.copy()

    def _report(self, batch: str, state: BatchAnswers, seen: int, final: bool = False) -> int:
        n = int(state.answered.sum())
        if self.progress is not None and (n != seen or final):
            total = state.answered.size
            if final:
                missing = total - int((~np.isnan(state.labels)).sum())
                self.progress(
                    f"queue batch {batch[:12]}: closed with {n}/{total} answered"
                    + (f"; going on without {missing} label(s)" if missing else "")
                )
            else:
                left = (
                    ""
                    if self.timeout_s is None
                    else (f", at most {max(state.posted_at + self.timeout_s - self.clock(), 0.0):.0f} s more")
                )
                self.progress(f"queue batch {batch[:12]}: {n}/{total} answered, waiting{left}")
        return n
