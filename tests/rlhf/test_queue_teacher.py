"""``rlhf.teachers.QueueTeacher`` on an in-memory queue: it posts a round once, waits until enough is
answered or the timeout (counted from the first posting) passes, closes the batch, returns NaN for what
nobody answered, and a restarted teacher finds its batch instead of asking again."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rlhf.loop import pairs_digest
from rlhf.rollouts import RolloutSegments
from rlhf.teachers import BatchAnswers, PreferenceQueue, QueueTeacher, Teacher


def segments(n: int, seed: int, length: int = 3) -> RolloutSegments:
    rng = np.random.default_rng(seed)
    states = rng.integers(0, 9, size=(n, length + 1))
    return RolloutSegments(
        states.copy(),
        rng.integers(0, 4, size=(n, length)),
        rng.normal(size=(n, length)),
        np.zeros((n, length), dtype=bool),
        np.zeros((n, length), dtype=bool),
        4,
        states,
    )


class MemoryQueue:
    """A PreferenceQueue in memory: ``give(batch, i, label)`` plays a participant's answer."""

    def __init__(self, now: list[float]) -> None:
        self.now = now
        self.batches: dict[str, dict[str, Any]] = {}
        self.posts = 0

    def post(self, batch_id: str, first: RolloutSegments, second: RolloutSegments) -> None:
        self.posts += 1
        if batch_id in self.batches:
            if self.batches[batch_id]["digest"] != pairs_digest(first, second):
                raise ValueError("other pairs")
            return
        n = len(first)
        self.batches[batch_id] = {
            "digest": pairs_digest(first, second),
            "answers": [[] for _ in range(n)],
            "posted_at": self.now[0],
            "closed": False,
        }

    def give(self, batch_id: str, i: int, label: float | None) -> bool:
        b = self.batches[batch_id]
        if b["closed"]:
            return False  # refused: the loop has moved on
        b["answers"][i].append(label)
        return True

    def answers(self, batch_id: str) -> BatchAnswers:
        b = self.batches[batch_id]
        given = [[x for x in a if x is not None] for a in b["answers"]]
        labels = np.array([np.mean(g) if g else np.nan for g in given])
        return BatchAnswers(labels, np.array([len(a) > 0 for a in b["answers"]]), b["posted_at"], b["closed"])

    def close(self, batch_id: str) -> BatchAnswers:
        self.batches[batch_id]["closed"] = True
        return self.answers(batch_id)


class Participant:
    """Answers pair ``order[k]`` with ``labels[order[k]]`` on the k-th pause of the teacher."""

    def __init__(self, queue: MemoryQueue, now: list[float], labels: list[float | None], order: list[int]):
        self.queue, self.now, self.labels, self.order = queue, now, labels, list(order)
        self.pauses = 0

    def sleep(self, seconds: float) -> None:
        self.pauses += 1
        self.now[0] += seconds
        (batch,) = self.queue.batches
        if self.order:
            i = self.order.pop(0)
            self.queue.give(batch, i, self.labels[i])


def make(
    labels: list[float | None], order: list[int], **kw: Any
) -> tuple[QueueTeacher, MemoryQueue, Participant]:
    now = [1000.0]
    queue = MemoryQueue(now)
    person = Participant(queue, now, labels, order)
    teacher = QueueTeacher(queue, poll_s=1.0, clock=lambda: now[0], sleep=person.sleep, **kw)
    return teacher, queue, person


def test_meets_the_protocols() -> None:
    teacher, queue, _ = make([], [])
    assert isinstance(queue, PreferenceQueue)
    assert isinstance(teacher, Teacher)


def test_waits_for_every_answer_by_default_and_returns_them_in_pair_order() -> None:
    first, second = segments(4, 0), segments(4, 1)
    teacher, queue, person = make([1.0, 0.0, 0.5, 1.0], [2, 0, 3, 1])
    labels = teacher(first, second)
    np.testing.assert_array_equal(labels, [1.0, 0.0, 0.5, 1.0])
    assert person.pauses == 4  # one answer per pause: returned at the first look with all four
    (batch,) = queue.batches.values()
    assert batch["closed"]


def test_proceed_at_goes_on_with_nan_for_the_unanswered_and_closes_the_batch() -> None:
    first, second = segments(4, 0), segments(4, 1)
    teacher, queue, person = make([1.0, 0.0, 0.5, 1.0], [3, 1, 0, 2], proceed_at=0.5)
    labels = teacher(first, second)
    np.testing.assert_array_equal(labels, [np.nan, 0.0, np.nan, 1.0])
    assert person.pauses == 2
    (batch_id,) = queue.batches
    assert not queue.give(batch_id, 0, 1.0)  # late answers are refused: the loop has moved on


def test_timeout_counts_from_the_first_posting_and_cant_tell_is_answered_without_a_label() -> None:
    first, second = segments(3, 0), segments(3, 1)
    # pair 1 is answered "can't tell" (no label) at the first pause; nobody answers the others
    teacher, queue, person = make([1.0, None, 0.0], [1], timeout_s=5.0)
    labels = teacher(first, second)
    assert np.isnan(labels).all()
    assert person.now[0] == 1005.0  # five polls of one second
    state = queue.answers(next(iter(queue.batches)))
    assert state.closed and state.answered.tolist() == [False, True, False]


def test_a_restarted_teacher_finds_its_batch_keeps_the_answers_and_the_deadline() -> None:
    first, second = segments(4, 0), segments(4, 1)
    now = [0.0]
    queue = MemoryQueue(now)

    class Killed(Exception):
        pass

    def killed_after_two(seconds: float) -> None:
        now[0] += seconds
        (batch,) = queue.batches
        answered = sum(bool(a) for a in queue.batches[batch]["answers"])
        if answered == 2:
            raise Killed
        queue.give(batch, answered, [1.0, 0.0, 1.0, 0.0][answered])

    with pytest.raises(Killed):
        QueueTeacher(queue, timeout_s=100.0, clock=lambda: now[0], sleep=killed_after_two)(first, second)
    (batch_id,) = queue.batches
    assert not queue.batches[batch_id]["closed"]  # still served while the loop is down
    queue.give(batch_id, 2, 1.0)  # someone answers meanwhile
    now[0] = 150.0  # the restart comes after the deadline: go on at once with what is there
    sleeps: list[float] = []
    labels = QueueTeacher(queue, timeout_s=100.0, clock=lambda: now[0], sleep=sleeps.append)(first, second)
    np.testing.assert_array_equal(labels, [1.0, 0.0, 1.0, np.nan])
    assert sleeps == [] and len(queue.batches) == 1
    # and once closed, the same labels again without waiting (killed after closing, before saving)
    again = QueueTeacher(queue, clock=lambda: now[0], sleep=sleeps.append)(first, second)
    np.testing.assert_array_equal(again, labels)
    assert sleeps == []


def test_an_empty_round_posts_nothing() -> None:
    teacher, queue, _ = make([], [])
    assert teacher(segments(0, 0), segments(0, 1)).shape == (0,)
    assert queue.posts == 0


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"timeout_s": -1.0}, "timeout_s"),
        ({"timeout_s": float("nan")}, "timeout_s"),
        ({"proceed_at": 0.0}, "proceed_at"),
        ({"proceed_at": 1.5}, "proceed_at"),
        ({"poll_s": 0.0}, "poll_s"),
    ],
)
def test_bad_settings_are_refused(kw: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        QueueTeacher(MemoryQueue([0.0]), **kw)


def test_a_queue_that_is_no_queue_is_refused() -> None:
    with pytest.raises(TypeError, match="PreferenceQueue"):
        QueueTeacher(object())  # type: ignore[arg-type]


def test_batch_answers_refuses_inconsistent_states() -> None:
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        BatchAnswers(np.array([1.5]), np.array([True]), 0.0, False)
    with pytest.raises(ValueError, match="not marked answered"):
        BatchAnswers(np.array([1.0]), np.array([False]), 0.0, False)


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(1, 8),
    proceed_at=st.floats(0.05, 1.0),
    data=st.data(),
)
def test_labels_are_the_answers_at_closing_and_nan_exactly_where_none(
    n: int, proceed_at: float, data: Any
) -> None:
    labels = data.draw(st.lists(st.sampled_from([0.0, 0.5, 1.0, None]), min_size=n, max_size=n))
    order = data.draw(st.permutations(range(n)))
    teacher, _, person = make(labels, list(order), proceed_at=proceed_at)
    out = teacher(segments(n, 0), segments(n, 1))
    answered = set(order[: person.pauses])
    assert len(answered) >= int(np.ceil(proceed_at * n - 1e-9))  # it waited for enough
    assert len(answered) - 1 < proceed_at * n or person.pauses == 0  # and not longer
    for i in range(n):
        if i in answered and labels[i] is not None:
            assert out[i] == labels[i]
        else:
            assert np.isnan(out[i])
