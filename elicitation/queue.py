"""A queue study: the app serves the pending queries of an online loop as they are produced.

``train.py online --teacher human --queue study.sqlite`` runs the online loop
(:class:`rlhf.loop.OnlineLoop`) with a :class:`rlhf.teachers.QueueTeacher` on :class:`StudyQueue`;
``train.py elicit --db study.sqlite --queue`` serves the same database to participants. The study
database is the one durable store of both processes (SQLite in WAL mode, every write one
``BEGIN IMMEDIATE`` transaction):

* **posting** a round (:meth:`StudyQueue.post`): the round's pairs are checked to be possible paths on
  the board (:func:`elicitation.pairs.check_segments_on_board`), then appended to the ``pairs`` table
  (pair ids stay ``0 … N−1``) with one ``queue_batches`` row and a ``queue_pairs`` row per pair, in one
  transaction. A batch is named by the digest of its pairs, so posting it again (a restarted loop)
  changes nothing, and other pairs under a known name are refused;
* **serving** (:func:`next_pair`): a participant is not given a fixed list of pairs at the start;
  each time their page asks for the next pair, they get an unanswered pair of an open batch that is
  not theirs yet — the ones no other participant has open first, then the oldest — appended to their
  assignments (left/right order seeded by ``(seed, participant, pair)``). With no such pair the page
  waits and reloads itself. After ``n_pairs`` answers the participant is done;
* **answering** goes through :func:`elicitation.store.record_answer`, unchanged: the participant's
  unforgeable id, only pairs assigned to them (so only pairs the loop posted), one answer per
  participant and pair, in order, and — for a queue study — never to a pair whose batch the loop has
  closed (410). An answer is acknowledged only after its transaction committed;
* **closing** (:meth:`StudyQueue.close`): the loop marks the batch closed and reads its answers in one
  transaction, so the labels it uses are exactly the answers accepted; a participant's open, unanswered
  pair of a closed batch is dropped from their assignments the next time their page is loaded.

Labels (:meth:`StudyQueue.answers`): each answer is turned into ``P(first ≻ second)`` in the loop's
orientation (left → 1, right → 0, same → ½, flipped where the pair was shown swapped; "can't tell" →
none), and a pair's label is the mean of its answers, NaN where there is none.
"""

from __future__ import annotations

import json
import os
import re
import sqlite3
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from delivery_env import Board, DeliveryMDP, compile_board, delivery_task
from elicitation.conditions import CHOICE_TO_LABEL, CONDITIONS
from elicitation.pairs import SegmentStats, board_values, check_segments_on_board, segment_stats
from elicitation.store import (
    Assignment,
    Participant,
    connect,
    init_study,
    open_existing,
    read_config,
    transaction,
)
from rlhf.rollouts import RolloutSegments
from rlhf.segments import DEFAULT_SEGMENT_LENGTH, Segments
from rlhf.teachers import BatchAnswers

__all__ = ["QueuePairs", "StudyQueue", "next_pair", "queue_config", "queue_summary"]

_BATCH_ID = re.compile(r"[0-9a-f]{16,64}")
MAX_BATCH_PAIRS = 10_000
"""Most pairs one batch may hold."""


def queue_config(board: Board, segment_length: int, **settings: Any) -> dict[str, Any]:
    """The stored config of a queue study (``settings``: the app's, as :func:`elicitation.create_app`
    stores them; defaults for the loop's side, which may create the database first)."""
    return {
        "board": board.to_strings(),
        "board_name": board.name,
        "segment_length": int(segment_length),
        "n_pool": 0,
        "pairs_source": "queue",
        "queue": True,
        "conditions": list(CONDITIONS),
        "n_pairs": 40,
        "seed": 0,
        "comprehension_check": True,
        "counterbalance": True,
        "completion_code": None,
        "completion_url": None,
        **settings,
    }


@dataclass(frozen=True, eq=False)
class QueuePairs:
    """The app's pair source in a queue study: pairs read from the database as the loop posts them."""

    board: Board
    segment_length: int = DEFAULT_SEGMENT_LENGTH
    mdp: DeliveryMDP = field(init=False, repr=False)
    values: NDArray[np.float64] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.segment_length < 1:
            raise ValueError(f"segment length: expected at least 1, got {self.segment_length}")
        mdp = compile_board(self.board)
        object.__setattr__(self, "mdp", mdp)
        object.__setattr__(self, "values", board_values(mdp))

    @classmethod
    def for_database(cls, db_path: str | os.PathLike[str], board: Board | None = None) -> QueuePairs:
        """The source for ``db_path``: its stored segment length if the database exists (the loop may
        have created it), else the default."""
        length = DEFAULT_SEGMENT_LENGTH
        if Path(db_path).is_file():
            conn = open_existing(db_path)
            try:
                length = int(read_config(conn).get("segment_length", length))
            finally:
                conn.close()
        return cls(delivery_task() if board is None else board, length)

    @property
    def length(self) -> int:
        return self.segment_length

    def pair(
        self, conn: sqlite3.Connection, pair_id: int
    ) -> tuple[Segments, Segments, SegmentStats, SegmentStats]:
        row = conn.execute("SELECT * FROM pairs WHERE pair_id = ?", (pair_id,)).fetchone()
        if row is None:
            raise KeyError(f"pair {pair_id} is not in the study database")
        first = Segments(
            np.array([json.loads(row["first_states"])]), np.array([json.loads(row["first_actions"])])
        )
        second = Segments(
            np.array([json.loads(row["second_states"])]), np.array([json.loads(row["second_actions"])])
        )
        return (
            first,
            second,
            segment_stats(self.mdp, first, self.values),
            segment_stats(self.mdp, second, self.values),
        )


def _check_batch_id(batch_id: object) -> str:
    if not isinstance(batch_id, str) or not _BATCH_ID.fullmatch(batch_id):
        raise ValueError(f"queue: batch id must be 16-64 lower-case hex digits (a digest), got {batch_id!r}")
    return batch_id


def _tabular(segments: RolloutSegments, which: str, n_actions: int) -> Segments:
    if segments.states is None:
        raise ValueError(
            f"queue: the {which} segments have no tabular states (info['state']); only the delivery env's "
            "segments can be shown to participants"
        )
    if segments.n_actions != n_actions:
        raise ValueError(
            f"queue: the {which} segments have {segments.n_actions} actions, the board {n_actions}"
        )
    return segments.to_segments()


class StudyQueue:
    """:class:`rlhf.teachers.PreferenceQueue` on a study database (module docstring).

    Args:
        db_path: the study database (created as a queue study if missing; an existing one must be a
            queue study on ``board`` with ``segment_length``-step segments).
        board: the board the segments are on (default: the delivery task).
        segment_length: L of the loop's segments.
        clock: the wall clock of ``posted_at`` (replaceable in tests).
    """

    def __init__(
        self,
        db_path: str | os.PathLike[str],
        board: Board | None = None,
        segment_length: int = DEFAULT_SEGMENT_LENGTH,
        *,
        clock: Any = time.time,
    ) -> None:
        self.db_path = Path(db_path)
        self.board = delivery_task() if board is None else board
        self.segment_length = int(segment_length)
        self.mdp = compile_board(self.board)
        self._clock = clock
        try:
            init_study(
                self.db_path, queue_config(self.board, self.segment_length), None, None, update_config=False
            )
        except ValueError as e:  # the loop names this database with --queue
            raise ValueError(
                str(e).replace("--db ", "--queue ", 1).replace("--db file", "--queue file")
            ) from None

    def _connect(self) -> sqlite3.Connection:
        return connect(self.db_path)

    def post(self, batch_id: str, first: RolloutSegments, second: RolloutSegments) -> None:
        batch_id = _check_batch_id(batch_id)
        a = _tabular(first, "first", self.mdp.n_actions)
        b = _tabular(second, "second", self.mdp.n_actions)
        if len(a) != len(b) or not 1 <= len(a) <= MAX_BATCH_PAIRS:
            raise ValueError(
                f"queue: expected 1..{MAX_BATCH_PAIRS} pairs, got {len(a)} and {len(b)} segments"
            )
        if a.length != self.segment_length or b.length != self.segment_length:
            raise ValueError(
                f"queue: the study shows {self.segment_length}-step segments, the loop posted "
                f"{a.length}-step ones; use the same segment length"
            )
        check_segments_on_board(self.mdp, a, "first")
        check_segments_on_board(self.mdp, b, "second")
        rows = [
            (json.dumps(a.states[i].tolist()), json.dumps(a.actions[i].tolist()),
             json.dumps(b.states[i].tolist()), json.dumps(b.actions[i].tolist()))
            for i in range(len(a))
        ]  # fmt: skip
        conn = self._connect()
        try:
            with transaction(conn):
                known = conn.execute(
                    "SELECT n_pairs FROM queue_batches WHERE batch_id = ?", (batch_id,)
                ).fetchone()
                if known is not None:
                    stored = conn.execute(
                        "SELECT p.first_states, p.first_actions, p.second_states, p.second_actions FROM queue_pairs q "
                        "JOIN pairs p ON p.pair_id = q.pair_id WHERE q.batch_id = ? ORDER BY q.position",
                        (batch_id,),
                    ).fetchall()
                    if [tuple(r) for r in stored] != rows:
                        raise ValueError(f"queue: batch {batch_id[:12]} is already posted with other pairs")
                    return
                start = int(conn.execute("SELECT COUNT(*) FROM pairs").fetchone()[0])
                conn.execute(
                    "INSERT INTO queue_batches (batch_id, n_pairs, posted_at) VALUES (?, ?, ?)",
                    (batch_id, len(rows), float(self._clock())),
                )
                conn.executemany(
                    "INSERT INTO pairs VALUES (?, ?, ?, ?, ?)", [(start + i, *r) for i, r in enumerate(rows)]
                )
                conn.executemany(
                    "INSERT INTO queue_pairs VALUES (?, ?, ?)",
                    [(start + i, batch_id, i) for i in range(len(rows))],
                )
        finally:
            conn.close()

    def answers(self, batch_id: str) -> BatchAnswers:
        conn = self._connect()
        try:
            conn.execute("BEGIN")  # one read snapshot for the batch row and its answers
            try:
                return _batch_answers(conn, _check_batch_id(batch_id))
            finally:
                conn.execute("COMMIT")
        finally:
            conn.close()

    def close(self, batch_id: str) -> BatchAnswers:
        conn = self._connect()
        try:
            with transaction(conn):
                conn.execute(
                    "UPDATE queue_batches SET closed_at = ? WHERE batch_id = ? AND closed_at IS NULL",
                    (float(self._clock()), _check_batch_id(batch_id)),
                )
                return _batch_answers(conn, batch_id)
        finally:
            conn.close()


def _batch_answers(conn: sqlite3.Connection, batch_id: str) -> BatchAnswers:
    batch = conn.execute("SELECT * FROM queue_batches WHERE batch_id = ?", (batch_id,)).fetchone()
    if batch is None:
        raise KeyError(f"queue: no batch {batch_id[:12]} was posted")
    n = int(batch["n_pairs"])
    sums, counts = np.zeros(n), np.zeros(n)
    answered = np.zeros(n, dtype=bool)
    for r in conn.execute(
        "SELECT q.position, x.choice, x.swapped FROM queue_pairs q JOIN answers x ON x.pair_id = q.pair_id "
        "WHERE q.batch_id = ?",
        (batch_id,),
    ):
        pos = int(r["position"])
        answered[pos] = True
        left = CHOICE_TO_LABEL[r["choice"]]  # P(left ≻ right), None for "can't tell"
        if left is not None:
            sums[pos] += 1.0 - left if r["swapped"] else left
            counts[pos] += 1
    labels = np.full(n, np.nan)
    np.divide(sums, counts, out=labels, where=counts > 0)
    return BatchAnswers(labels, answered, float(batch["posted_at"]), batch["closed_at"] is not None)


def next_pair(
    conn: sqlite3.Connection, participant: Participant, max_pairs: int, seed: int, counterbalance: bool
) -> tuple[Assignment | Literal["done", "waiting"], int]:
    """The pair to show ``participant`` now (assigning a new one if needed), or ``"done"`` after
    ``max_pairs`` answers, or ``"waiting"`` when the loop has no open pair for them; with the number
    of pairs they have answered. One transaction."""
    with transaction(conn):
        pid = participant.id
        # Unanswered pairs of closed batches are withdrawn from the participant's order.
        conn.execute(
            "DELETE FROM assignments WHERE participant_id = ? AND pair_id IN (SELECT q.pair_id FROM queue_pairs q "
            "JOIN queue_batches b ON b.batch_id = q.batch_id WHERE b.closed_at IS NOT NULL) AND NOT EXISTS "
            "(SELECT 1 FROM answers x WHERE x.participant_id = assignments.participant_id "
            "AND x.pair_id = assignments.pair_id)",
            (pid,),
        )
        done = int(
            conn.execute("SELECT COUNT(*) FROM answers WHERE participant_id = ?", (pid,)).fetchone()[0]
        )
        open_row = conn.execute(
            "SELECT a.position, a.pair_id, a.swapped FROM assignments a LEFT JOIN answers x "
            "ON x.participant_id = a.participant_id AND x.pair_id = a.pair_id "
            "WHERE a.participant_id = ? AND x.id IS NULL ORDER BY a.position LIMIT 1",
            (pid,),
        ).fetchone()
        if open_row is not None:
            return Assignment(int(open_row[0]), int(open_row[1]), bool(open_row[2]), None), done
        if done >= max_pairs:
            return "done", done
        row = conn.execute(
            "SELECT q.pair_id FROM queue_pairs q JOIN queue_batches b ON b.batch_id = q.batch_id "
            "WHERE b.closed_at IS NULL "
            "AND NOT EXISTS (SELECT 1 FROM answers x WHERE x.pair_id = q.pair_id) "
            "AND NOT EXISTS (SELECT 1 FROM assignments a WHERE a.pair_id = q.pair_id AND a.participant_id = ?) "
            "ORDER BY (SELECT COUNT(*) FROM assignments a WHERE a.pair_id = q.pair_id), b.posted_at, q.pair_id "
            "LIMIT 1",
            (pid,),
        ).fetchone()
        if row is None:
            return "waiting", done
        pair_id = int(row[0])
        position = int(
            conn.execute(
                "SELECT COALESCE(MAX(position) + 1, 0) FROM assignments WHERE participant_id = ?", (pid,)
            ).fetchone()[0]
        )
        swapped = bool(counterbalance and np.random.default_rng([seed, 2, pid, pair_id]).random() < 0.5)
        conn.execute("INSERT INTO assignments VALUES (?, ?, ?, ?)", (pid, position, pair_id, int(swapped)))
        return Assignment(position, pair_id, swapped, None), done


def queue_summary(conn: sqlite3.Connection) -> dict[str, int]:
    """Batches (open, closed), queue pairs and queue pairs answered so far."""
    one = lambda sql: int(conn.execute(sql).fetchone()[0])  # noqa: E731
    return {
        "batches_open": one("SELECT COUNT(*) FROM queue_batches WHERE closed_at IS NULL"),
        "batches_closed": one("SELECT COUNT(*) FROM queue_batches WHERE closed_at IS NOT NULL"),
        "pairs": one("SELECT COUNT(*) FROM queue_pairs"),
        "pairs_answered": one(
            "SELECT COUNT(*) FROM queue_pairs q WHERE EXISTS (SELECT 1 FROM answers x WHERE x.pair_id = q.pair_id)"
        ),
    }
