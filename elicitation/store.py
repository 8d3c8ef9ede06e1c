"""The study database: SQLite through the standard library, one connection per request, WAL mode.

Tables (see ``docs/elicitation.md``):

* ``study`` — one row per key: ``config`` (JSON: board rows, segment length, seed, conditions, …) and
  ``schema_version``;
* ``pairs`` — the pool of segment pairs, ``pair_id`` = the pool index, states and actions as JSON lists;
* ``participants`` — one row per session: a random unforgeable ``token`` (what the participant's links
  carry), the assigned ``condition``, the recruitment platform's ids (Prolific's PROLIFIC_PID,
  STUDY_ID, SESSION_ID), the comprehension-check record and a completion code;
* ``assignments`` — the ordered pairs each participant is shown and whether the two segments are
  swapped on screen (``swapped = 1``: the pool's *second* segment is drawn on the left);
* ``answers`` — one row per answer: participant, pair, condition, choice, time; ``UNIQUE(participant_id,
  pair_id)`` makes a second answer to the same pair impossible, whatever the server does;
* ``queue_batches``, ``queue_pairs`` — only in a queue study (:mod:`elicitation.queue`): the batches of
  pairs an online loop posted, and which pool pair is which position of which batch.

Every write runs in one ``BEGIN IMMEDIATE`` transaction, so concurrent participants never see or leave
a half-written state.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import sqlite3
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from numpy.typing import NDArray

from elicitation.conditions import CHOICES, CONDITIONS
from rlhf.segments import Segments

SCHEMA_VERSION = 3  # 2: participants.external_study_id, external_session_id; 3: queue_batches, queue_pairs
BUSY_TIMEOUT_S = 30.0
TOKEN_BYTES = 18  # 144 random bits; the token is 24 url-safe characters
MAX_TOKEN_CHARS = 64
MAX_EXTERNAL_ID_CHARS = 100
MAX_PAIR_ID = 2**31 - 1  # pair ids are pool indices; anything larger is unknown

_CONDITION_SQL = ", ".join(f"'{c}'" for c in CONDITIONS)
_CHOICE_SQL = ", ".join(f"'{c}'" for c in CHOICES)

SCHEMA = f"""
CREATE TABLE IF NOT EXISTS study (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS pairs (
    pair_id        INTEGER PRIMARY KEY,
    first_states   TEXT NOT NULL,
    first_actions  TEXT NOT NULL,
    second_states  TEXT NOT NULL,
    second_actions TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS participants (
    id              INTEGER PRIMARY KEY AUTOINCREMENT,
    token           TEXT NOT NULL UNIQUE,
    condition       TEXT NOT NULL CHECK (condition IN ({_CONDITION_SQL})),
    created_at      TEXT NOT NULL,
    external_id     TEXT,
    external_study_id   TEXT,
    external_session_id TEXT,
    check_attempts  INTEGER NOT NULL DEFAULT 0,
    check_passed_at TEXT,
    completion_code TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS assignments (
    participant_id INTEGER NOT NULL REFERENCES participants(id),
    position       INTEGER NOT NULL,
    pair_id        INTEGER NOT NULL REFERENCES pairs(pair_id),
    swapped        INTEGER NOT NULL CHECK (swapped IN (0, 1)),
    PRIMARY KEY (participant_id, position),
    UNIQUE (participant_id, pair_id)
);
CREATE TABLE IF NOT EXISTS answers (
    id             INTEGER PRIMARY KEY AUTOINCREMENT,
    participant_id INTEGER NOT NULL REFERENCES participants(id),
    pair_id        INTEGER NOT NULL REFERENCES pairs(pair_id),
    condition      TEXT NOT NULL CHECK (condition IN ({_CONDITION_SQL})),
    choice         TEXT NOT NULL CHECK (choice IN ({_CHOICE_SQL})),
    swapped        INTEGER NOT NULL CHECK (swapped IN (0, 1)),
    answered_at    TEXT NOT NULL,
    response_ms    INTEGER CHECK (response_ms IS NULL OR response_ms >= 0),
    UNIQUE (participant_id, pair_id),
    FOREIGN KEY (participant_id, pair_id) REFERENCES assignments(participant_id, pair_id)
);
CREATE INDEX IF NOT EXISTS answers_by_condition ON answers(condition);
CREATE INDEX IF NOT EXISTS answers_by_pair ON answers(pair_id);
CREATE TABLE IF NOT EXISTS queue_batches (
    batch_id  TEXT PRIMARY KEY,
    n_pairs   INTEGER NOT NULL CHECK (n_pairs >= 1),
    posted_at REAL NOT NULL,
    closed_at REAL
);
CREATE TABLE IF NOT EXISTS queue_pairs (
    pair_id  INTEGER PRIMARY KEY REFERENCES pairs(pair_id),
    batch_id TEXT NOT NULL REFERENCES queue_batches(batch_id),
    position INTEGER NOT NULL CHECK (position >= 0),
    UNIQUE (batch_id, position)
);
"""


class Refused(Exception):
    """A request the store will not carry out; ``status`` is the HTTP status to answer with."""

    def __init__(self, status: int, message: str, *, headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.message = message
        self.headers = dict(headers or {})


def now_iso() -> str:
    """UTC time with milliseconds, ISO 8601."""
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


def connect(db_path: str | os.PathLike[str]) -> sqlite3.Connection:
    """A new connection in autocommit mode (transactions are explicit), foreign keys on."""
    conn = sqlite3.connect(os.fspath(db_path), timeout=BUSY_TIMEOUT_S, isolation_level=None)
    conn.row_factory = sqlite3.Row
    conn.execute("PRAGMA foreign_keys = ON")
    conn.execute("PRAGMA synchronous = NORMAL")  # WAL + NORMAL: committed rows survive a crash of the app
    return conn


@contextlib.contextmanager
def transaction(conn: sqlite3.Connection) -> Iterator[sqlite3.Connection]:
    """``BEGIN IMMEDIATE`` … ``COMMIT`` (``ROLLBACK`` on any exception)."""
    conn.execute("BEGIN IMMEDIATE")
    try:
        yield conn
    except BaseException:
        conn.execute("ROLLBACK")
        raise
    conn.execute("COMMIT")


def _segments_rows(first: Segments, second: Segments) -> list[tuple[int, str, str, str, str]]:
    return [
        (
            i,
            json.dumps(first.states[i].tolist()),
            json.dumps(first.actions[i].tolist()),
            json.dumps(second.states[i].tolist()),
            json.dumps(second.actions[i].tolist()),
        )
        for i in range(len(first))
    ]


def init_study(
    db_path: str | os.PathLike[str],
    config: dict[str, Any],
    first: Segments | None,
    second: Segments | None,
    *,
    update_config: bool = True,
) -> dict[str, Any]:
    """Create the database (WAL mode) and store the study, or open an existing one.

    An existing database must hold the same pairs and board: a study's data only make sense with the
    pairs it showed. Other settings (conditions, check, pairs per participant) may change between
    runs; the new ones are stored. ``first = second = None`` is a **queue study**
    (``config["queue"]`` true, :mod:`elicitation.queue`): its pairs arrive from an online loop, so an
    existing database must be a queue study on the same board with the same segment length.
    ``update_config=False`` checks an existing study but keeps its stored settings (the online loop's
    side of a queue study opens the database without changing how the app serves it).

    Returns:
        The stored config.

    Raises:
        ValueError: the file is not a study database, or it holds different pairs.
    """
    path = Path(db_path)
    if path.exists() and path.is_dir():
        raise ValueError(f"--db {path}: is a directory, expected a database file")
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        conn = connect(path)
    except sqlite3.Error as e:
        raise ValueError(f"--db {path}: not a study database ({e})") from None
    try:
        try:
            conn.execute("PRAGMA journal_mode = WAL")
            conn.executescript(SCHEMA)
            _migrate(conn)
        except sqlite3.DatabaseError as e:
            raise ValueError(f"--db {path}: not a study database ({e})") from None
        rows = [] if first is None or second is None else _segments_rows(first, second)
        with transaction(conn):
            stored = conn.execute("SELECT value FROM study WHERE key = 'config'").fetchone()
            if stored is None:
                conn.executemany("INSERT INTO pairs VALUES (?, ?, ?, ?, ?)", rows)
                conn.execute("INSERT INTO study VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
                conn.execute("INSERT INTO study VALUES ('config', ?)", (json.dumps(config),))
                return dict(config)
            old = json.loads(stored["value"])
            if old.get("board") != config.get("board"):
                raise ValueError(f"--db {path}: holds a study on another board; use a new --db file")
            if bool(old.get("queue")) != (first is None):
                raise ValueError(
                    f"--db {path}: holds a study "
                    + (
                        "whose pairs come from an online loop's queue; add --queue"
                        if old.get("queue")
                        else "with a fixed pool of pairs, not a queue; use a new --db file for a queue study"
                    )
                )
            if first is None:
                if old.get("segment_length") != config.get("segment_length"):
                    raise ValueError(
                        f"--db {path}: holds a queue study of {old.get('segment_length')}-step segments, "
                        f"not {config.get('segment_length')}; use a new --db file"
                    )
                if not update_config:
                    return dict(old)
                conn.execute("UPDATE study SET value = ? WHERE key = 'config'", (json.dumps(config),))
                return dict(config)
            have = [tuple(r) for r in conn.execute("SELECT * FROM pairs ORDER BY pair_id")]
            if have != rows:
                raise ValueError(
                    f"--db {path}: holds a study with other segment pairs ({len(have)} pairs, from "
                    f"{old.get('pairs_source', '?')}); start it with the same --pairs/--seed/--pool-size, "
                    "or use a new --db file"
                )
            conn.execute("UPDATE study SET value = ? WHERE key = 'config'", (json.dumps(config),))
            return dict(config)
    finally:
        conn.close()


def _migrate(conn: sqlite3.Connection) -> None:
    """Bring a database of an earlier schema version up to :data:`SCHEMA_VERSION` (columns added only)."""
    with transaction(conn):
        columns = {r["name"] for r in conn.execute("PRAGMA table_info(participants)")}
        for column in ("external_study_id", "external_session_id"):
            if column not in columns:
                conn.execute(f"ALTER TABLE participants ADD COLUMN {column} TEXT")
        if conn.execute("SELECT 1 FROM study WHERE key = 'schema_version'").fetchone() is not None:
            conn.execute("UPDATE study SET value = ? WHERE key = 'schema_version'", (str(SCHEMA_VERSION),))


def read_config(conn: sqlite3.Connection) -> dict[str, Any]:
    row = conn.execute("SELECT value FROM study WHERE key = 'config'").fetchone()
    if row is None:
        raise ValueError("the database holds no study (start one with `train.py elicit`)")
    return dict(json.loads(row["value"]))


def read_pairs(conn: sqlite3.Connection) -> tuple[Segments, Segments]:
    """The pool stored in the database, ``(first, second)``."""
    rows = conn.execute("SELECT * FROM pairs ORDER BY pair_id").fetchall()
    if not rows:
        raise ValueError("the database holds no segment pairs")
    if [r["pair_id"] for r in rows] != list(range(len(rows))):
        raise ValueError("the database's pair ids are not 0..N-1")

    def arr(key: str) -> NDArray[np.int64]:
        return np.array([json.loads(r[key]) for r in rows], dtype=np.int64)

    return (
        Segments(arr("first_states"), arr("first_actions")),
        Segments(arr("second_states"), arr("second_actions")),
    )


def open_existing(db_path: str | os.PathLike[str]) -> sqlite3.Connection:
    """Connect to an existing study database (``ValueError`` if the file is missing or not one)."""
    path = Path(db_path)
    if not path.is_file():
        raise ValueError(f"--db {path}: no such database file")
    conn: sqlite3.Connection | None = None
    try:
        conn = connect(path)
        read_config(conn)
    except sqlite3.DatabaseError as e:
        if conn is not None:
            conn.close()
        raise ValueError(f"--db {path}: not a study database ({e})") from None
    except ValueError as e:
        if conn is not None:
            conn.close()
        raise ValueError(f"--db {path}: {e}") from None
    return conn


# --------------------------------------------------------------------------- participants


@dataclass(frozen=True)
class Participant:
    id: int
    token: str
    condition: str
    check_passed: bool
    check_attempts: int
    completion_code: str
    external_id: str | None


def _participant(row: sqlite3.Row) -> Participant:
    return Participant(
        id=int(row["id"]),
        token=str(row["token"]),
        condition=str(row["condition"]),
        check_passed=row["check_passed_at"] is not None,
        check_attempts=int(row["check_attempts"]),
        completion_code=str(row["completion_code"]),
        external_id=row["external_id"],
    )


def create_participant(
    conn: sqlite3.Connection,
    *,
    conditions: tuple[str, ...],
    n_pool: int,
    n_pairs: int,
    seed: int,
    counterbalance: bool,
    check_required: bool,
    external_id: str | None = None,
    external_study_id: str | None = None,
    external_session_id: str | None = None,
    completion_code: str | None = None,
) -> Participant:
    """Insert a participant with a fresh random token and their assigned pairs, in one transaction.

    ``completion_code`` is the code shown at the end (the platform's study code); ``None`` makes a
    random 8-character one for this participant.

    The condition and pairs are a pure function of ``(seed, participant number)``, so a restarted
    server continues the same sequence: participants ``3k+1 … 3k+3`` get the conditions in an order
    drawn by ``default_rng([seed, 0, k])`` (block randomisation: the conditions stay balanced), and
    participant ``i`` gets ``n_pairs`` distinct pairs drawn by ``default_rng([seed, 1, i])``, each
    shown with its segments swapped on screen with probability 1/2 when ``counterbalance``.
    """
    token = secrets.token_urlsafe(TOKEN_BYTES)
    code = secrets.token_hex(4).upper() if completion_code is None else completion_code
    with transaction(conn):
        cur = conn.execute(
            "INSERT INTO participants (token, condition, created_at, external_id, external_study_id, "
            "external_session_id, completion_code, check_passed_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
            (
                token,
                conditions[0],
                now_iso(),
                external_id,
                external_study_id,
                external_session_id,
                code,
                None if check_required else "not required",
            ),
        )
        pid = int(cur.lastrowid or 0)
        k = len(conditions)
        order = np.random.default_rng([seed, 0, (pid - 1) // k]).permutation(k)
        condition = conditions[int(order[(pid - 1) % k])]
        rng = np.random.default_rng([seed, 1, pid])
        chosen = rng.choice(n_pool, size=n_pairs, replace=False)
        swapped = rng.random(n_pairs) < 0.5 if counterbalance else np.zeros(n_pairs, dtype=bool)
        conn.execute("UPDATE participants SET condition = ? WHERE id = ?", (condition, pid))
        conn.executemany(
            "INSERT INTO assignments VALUES (?, ?, ?, ?)",
            [(pid, j, int(chosen[j]), int(swapped[j])) for j in range(n_pairs)],
        )
        row = conn.execute("SELECT * FROM participants WHERE id = ?", (pid,)).fetchone()
    return _participant(row)


def find_participant(conn: sqlite3.Connection, token: object) -> Participant:
    """The participant with this token (``Refused(403)`` for anything else: a forged id)."""
    if not isinstance(token, str) or not 0 < len(token) <= MAX_TOKEN_CHARS:
        raise Refused(403, "unknown participant id")
    row = conn.execute("SELECT * FROM participants WHERE token = ?", (token,)).fetchone()
    if row is None:
        raise Refused(403, "unknown participant id")
    return _participant(row)


def record_check(conn: sqlite3.Connection, participant: Participant, passed: bool) -> None:
    with transaction(conn):
        conn.execute(
            "UPDATE participants SET check_attempts = check_attempts + 1, "
            "check_passed_at = CASE WHEN ? AND check_passed_at IS NULL THEN ? ELSE check_passed_at END "
            "WHERE id = ?",
            (int(passed), now_iso(), participant.id),
        )


@dataclass(frozen=True)
class Assignment:
    position: int
    pair_id: int
    swapped: bool
    choice: str | None


def assignments(conn: sqlite3.Connection, participant: Participant) -> list[Assignment]:
    """The participant's pairs in order, with their answers so far."""
    rows = conn.execute(
        "SELECT a.position, a.pair_id, a.swapped, x.choice FROM assignments a "
        "LEFT JOIN answers x ON x.participant_id = a.participant_id AND x.pair_id = a.pair_id "
        "WHERE a.participant_id = ? ORDER BY a.position",
        (participant.id,),
    ).fetchall()
    return [Assignment(int(r[0]), int(r[1]), bool(r[2]), r[3]) for r in rows]


def record_answer(
    conn: sqlite3.Connection,
    token: object,
    pair_id: object,
    choice: object,
    response_ms: object = None,
    *,
    check_required: bool,
    queue: bool = False,
) -> tuple[Participant, int]:
    """Validate and store one answer in one transaction; returns the participant and the answer's row id.

    Pairs are answered in the order they are shown: the pair at position ``k`` is accepted only when
    positions ``0 … k−1`` have answers. In a queue study (``queue``) a pair whose batch the online loop
    has closed is no longer answerable (410).

    Raises:
        Refused: 400 bad choice / pair id / response time, 403 forged participant or check not passed,
            404 pair unknown or not one of this participant's, 409 pair already answered or an earlier
            pair still open, 410 a queue pair the loop no longer asks.
    """
    if not isinstance(choice, str) or choice not in CHOICES:
        raise Refused(400, f"choice must be one of {', '.join(CHOICES)}")
    if isinstance(pair_id, bool) or not isinstance(pair_id, int):
        raise Refused(400, "pair must be an integer pair id")
    if not 0 <= pair_id <= MAX_PAIR_ID:
        # Also keeps ids SQLite cannot hold (|id| ≥ 2**63, an OverflowError) away from the query.
        raise Refused(404, f"pair {pair_id} is not a pair of this study")
    if response_ms is not None and (
        isinstance(response_ms, bool)
        or not isinstance(response_ms, (int, float))
        or not 0 <= response_ms <= 86_400_000
    ):
        raise Refused(400, "response_ms must be a number of milliseconds between 0 and 86400000")
    with transaction(conn):
        participant = find_participant(conn, token)
        if check_required and not participant.check_passed:
            raise Refused(403, "the comprehension check has not been passed yet")
        row = conn.execute(
            "SELECT position, swapped FROM assignments WHERE participant_id = ? AND pair_id = ?",
            (participant.id, pair_id),
        ).fetchone()
        if row is None:
            raise Refused(404, f"pair {pair_id} is not one of this participant's pairs")
        if queue and _withdrawn(conn, pair_id):
            raise Refused(
                410,
                f"pair {pair_id} is no longer asked: the learner has moved on without it; reload your study "
                "page for the next pair",
            )
        first_open = conn.execute(
            "SELECT a.position, a.pair_id FROM assignments a LEFT JOIN answers x "
            "ON x.participant_id = a.participant_id AND x.pair_id = a.pair_id "
            "WHERE a.participant_id = ? AND x.id IS NULL ORDER BY a.position LIMIT 1",
            (participant.id,),
        ).fetchone()
        if first_open is not None and first_open["position"] < row["position"]:
            raise Refused(
                409,
                f"pair {pair_id} is number {row['position'] + 1} in this participant's order; pair "
                f"{first_open['pair_id']} (number {first_open['position'] + 1}) must be answered first",
            )
        try:
            cur = conn.execute(
                "INSERT INTO answers (participant_id, pair_id, condition, choice, swapped, answered_at, "
                "response_ms) VALUES (?, ?, ?, ?, ?, ?, ?)",
                (
                    participant.id,
                    pair_id,
                    participant.condition,
                    choice,
                    int(row["swapped"]),
                    now_iso(),
                    None if response_ms is None else int(response_ms),
                ),
            )
        except sqlite3.IntegrityError:
            raise Refused(409, f"pair {pair_id} has already been answered") from None
    return participant, int(cur.lastrowid or 0)


def _withdrawn(conn: sqlite3.Connection, pair_id: int) -> bool:
    """Whether ``pair_id`` belongs to a queue batch that is closed."""
    row = conn.execute(
        "SELECT b.closed_at FROM queue_pairs q JOIN queue_batches b ON b.batch_id = q.batch_id "
        "WHERE q.pair_id = ?",
        (pair_id,),
    ).fetchone()
    return row is not None and row[0] is not None


# --------------------------------------------------------------------------- summary / export


def summary(conn: sqlite3.Connection) -> dict[str, Any]:
    """Counts per condition: participants, completed participants, answers by choice."""
    out: dict[str, Any] = {}
    for c in CONDITIONS:
        out[c] = {"participants": 0, "completed": 0, "answers": 0, **{ch: 0 for ch in CHOICES}}
    for r in conn.execute("SELECT condition, COUNT(*) FROM participants GROUP BY condition"):
        out[r[0]]["participants"] = int(r[1])
    for r in conn.execute(
        "SELECT p.condition, COUNT(*) FROM participants p WHERE "
        "(SELECT COUNT(*) FROM answers x WHERE x.participant_id = p.id) >= "
        "(SELECT COUNT(*) FROM assignments a WHERE a.participant_id = p.id) GROUP BY p.condition"
    ):
        out[r[0]]["completed"] = int(r[1])
    for r in conn.execute("SELECT condition, choice, COUNT(*) FROM answers GROUP BY condition, choice"):
        out[r[0]][r[1]] = int(r[2])
        out[r[0]]["answers"] += int(r[2])
    return out


def answer_rows(conn: sqlite3.Connection, condition: str) -> list[sqlite3.Row]:
    """All answers of one condition, in the order they were given."""
    return conn.execute(
        "SELECT x.id, x.pair_id, x.choice, x.swapped, x.answered_at, x.response_ms, p.id AS participant, "
        "p.check_attempts FROM answers x JOIN participants p ON p.id = x.participant_id "
        "WHERE x.condition = ? ORDER BY x.id",
        (condition,),
    ).fetchall()
