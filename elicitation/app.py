"""The Flask application: instructions, comprehension check, segment pairs, answers, summary, export.

Participant flow (HTML, works without JavaScript)::

    GET  /                          welcome page, "Start" → POST /start
    POST /start                     new participant (random token) → /p/<token>/instructions
    GET  /p/<token>/instructions    the task and its money rules, and the condition's numbers
    GET  /p/<token>                 the comprehension check, the next pair, the end page, or (in a
                                    queue study, while the loop has no pair open) a page that waits
    POST /p/<token>/check           grade the check
    POST /p/<token>/answer          store one answer (form fields pair, choice, response_ms)

JSON API (the same rules; used by scripted clients and the load test)::

    POST /api/participants          {"external_id"?} → 201 {"participant", "condition", "pairs", …}
    GET  /api/participants/<token>  the participant's pairs and answers so far
    GET  /api/participants/<token>/next  the pair to answer now: its id and the left/right segments
    POST /api/answers               {"participant", "pair", "choice", "response_ms"?} → 201

Researcher pages, behind the start-up token (``?token=`` or ``Authorization: Bearer``)::

    GET  /summary                   answers per condition (HTML); /api/summary (JSON)
    GET  /export/<condition>.npz    that condition's PreferenceDataset

Refusals: 400 malformed body (not JSON, nested too deep, unknown fields), a choice outside the four
or a ``Host`` not in ``allowed_hosts``; 403 forged participant id / missing token / check not passed /
a state-changing request from a foreign ``Origin`` or ``Referer``; 404 unknown pair; 409 second answer
to a pair or an answer out of order; 410 a queue pair the online loop no longer asks; 413 body over
``max_content_length``; 415 a JSON endpoint called without ``Content-Type: application/json``; 429 too many new participants (with ``Retry-After``). A
refused request stores nothing.
"""

from __future__ import annotations

import hmac
import os
import re
import sqlite3
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any
from urllib.parse import quote, urlsplit

from flask import Flask, Response, abort, g, jsonify, redirect, render_template, request, url_for
from markupsafe import Markup
from werkzeug.exceptions import HTTPException

from elicitation import store
from elicitation.check import QUESTIONS, grade
from elicitation.conditions import (
    CHOICE_LABELS,
    CHOICES,
    CONDITION_TITLES,
    CONDITIONS,
    check_conditions,
    money,
    plain_money,
)
from elicitation.links import ExportLinks
from elicitation.pairs import PairPool, PairSource
from elicitation.queue import QueuePairs, next_pair, queue_config, queue_summary
from elicitation.ratelimit import RateLimiter, retry_after_header
from elicitation.server import redact
from elicitation.store import Refused
from elicitation.svg import board_svg, legend_icon
from rlhf.io import loads_json

DEFAULT_MAX_CONTENT_LENGTH = 16 * 1024
"""Largest accepted request body (bytes); larger ones get 413."""
MAX_JSON_DEPTH = 8
"""Deepest nesting accepted in a JSON body (the API's bodies are flat objects: depth 1)."""
LOOPBACK_HOSTS: tuple[str, ...] = ("localhost", "127.0.0.1", "[::1]")
"""The default ``allowed_hosts``: the names of this machine's loopback interface."""
DEFAULT_PARTICIPANTS_PER_MINUTE = 120
"""New participants per minute, all clients together (also the burst size)."""
DEFAULT_PARTICIPANTS_PER_MINUTE_PER_CLIENT = 20
"""New participants per minute from one client address (also the burst size)."""
COMPLETION_CODE_PLACEHOLDER = "{completion_code}"
"""Written in ``completion_url``, replaced by the participant's completion code."""
_COMPLETION_CODE = re.compile(r"[A-Za-z0-9_-]{1,64}")
PLATFORM_FIELDS = {
    "external_id": ("external_id", "PROLIFIC_PID"),
    "external_study_id": ("external_study_id", "STUDY_ID"),
    "external_session_id": ("external_session_id", "SESSION_ID"),
}
"""Participant fields recorded from the study link: field -> (its name, Prolific's query parameter)."""


def check_completion(code: str | None, url: str | None) -> None:
    """Raise ``ValueError`` unless ``code`` is 1–64 letters, digits, ``_`` or ``-`` and ``url`` an
    absolute ``https://`` (or ``http://``) URL of printable characters."""
    if code is not None and not _COMPLETION_CODE.fullmatch(code):
        raise ValueError(
            f"completion code: expected 1-64 letters, digits, '_' or '-' (as a platform gives it), got {code!r}"
        )
    if url is not None:
        parts = urlsplit(url)
        if (
            parts.scheme not in ("https", "http")
            or not parts.netloc
            or len(url) > 2000
            or not url.isprintable()
            or any(c.isspace() for c in url)
        ):
            raise ValueError(
                "completion URL: expected an absolute https:// URL without spaces (at most 2000 characters), "
                f"e.g. https://app.prolific.com/submissions/complete?cc=CODE; got {url[:80]!r}"
            )


class StudyFlask(Flask):
    """Flask whose error log redacts participant ids and query values from the request path."""

    def log_exception(
        self, exc_info: tuple[type, BaseException, TracebackType] | tuple[None, None, None]
    ) -> None:
        self.logger.error("Exception on %s [%s]", redact(request.path), request.method, exc_info=exc_info)


@dataclass(frozen=True)
class Study:
    """What one running app serves (kept in ``app.extensions["elicitation"]``)."""

    db_path: Path
    pool: PairSource
    conditions: tuple[str, ...]
    token: str
    n_pairs: int
    seed: int
    comprehension_check: bool
    counterbalance: bool
    completion_code: str | None = None
    """One code for everyone (a platform's study code); ``None``: a random code per participant."""
    completion_url: str | None = None
    """Where the end page sends the participant (``{completion_code}`` in it is filled in)."""
    queue: bool = False
    """A queue study: pairs come from an online loop (:mod:`elicitation.queue`), one at a time;
    ``n_pairs`` is then the most a participant answers."""


def create_app(
    db_path: str | os.PathLike[str],
    pairs: PairPool | QueuePairs,
    conditions: str | tuple[str, ...] | list[str] = CONDITIONS,
    token: str = "",
    *,
    n_pairs: int = 40,
    seed: int = 0,
    comprehension_check: bool = True,
    counterbalance: bool = True,
    max_content_length: int = DEFAULT_MAX_CONTENT_LENGTH,
    pairs_source: str = "sampler",
    allowed_hosts: Sequence[str] | None = LOOPBACK_HOSTS,
    participants_per_minute: int = DEFAULT_PARTICIPANTS_PER_MINUTE,
    participants_per_minute_per_client: int = DEFAULT_PARTICIPANTS_PER_MINUTE_PER_CLIENT,
    completion_code: str | None = None,
    completion_url: str | None = None,
) -> Flask:
    """Build the app and create (or reopen) the study database.

    Args:
        db_path: SQLite file (created if missing; WAL mode).
        pairs: the pool of pairs (pair id = index in the pool), or :class:`~elicitation.queue.QueuePairs`
            for a queue study: the pairs an online loop posts to the database
            (``train.py online --teacher human``), served as they arrive.
        conditions: the conditions participants are assigned to (one name = fixed; several = random,
            block-balanced, seeded).
        token: the researcher token that protects the summary and export (at least 16 characters).
        n_pairs: pairs shown to each participant (distinct pairs from the pool; in a queue study the
            most one participant answers).
        seed: seeds the condition and pair assignment (a function of seed and participant number).
        comprehension_check: participants must pass the check before answering.
        counterbalance: show each pair's segments in random left/right order.
        max_content_length: largest request body in bytes.
        pairs_source: where the pool came from (stored in the database config).
        allowed_hosts: host names the ``Host`` header may name (port ignored; ``.example.org`` also
            allows its subdomains); others get 400. ``None`` allows any (only behind a proxy that
            checks it).
        participants_per_minute: new participants per minute from all clients (token bucket of that
            size; 0 = no limit); beyond it 429 with ``Retry-After``.
        participants_per_minute_per_client: the same per client address.
        completion_code: the code shown at the end to everyone (e.g. the platform's study completion
            code); default a random code per participant, stored with them.
        completion_url: where the end page sends the participant, e.g.
            ``https://app.prolific.com/submissions/complete?cc=CODE`` (``{completion_code}`` in it is
            replaced by the participant's code).
    """
    conds = check_conditions(conditions)
    if not isinstance(token, str) or len(token) < 16:
        raise ValueError("token: expected a secret of at least 16 characters (see secrets.token_urlsafe)")
    queue = isinstance(pairs, QueuePairs)
    if queue and n_pairs < 1:
        raise ValueError(f"n_pairs: expected at least 1, got {n_pairs}")
    if isinstance(pairs, PairPool) and not 1 <= n_pairs <= len(pairs):
        raise ValueError(f"n_pairs: expected 1..{len(pairs)} (the pool's size), got {n_pairs}")
    if max_content_length < 1024:
        raise ValueError(f"max_content_length: expected at least 1024 bytes, got {max_content_length}")
    check_completion(completion_code, completion_url)
    if allowed_hosts is not None:
        allowed_hosts = tuple(allowed_hosts)
        if not allowed_hosts or not all(isinstance(h, str) and h for h in allowed_hosts):
            raise ValueError(f"allowed_hosts: expected host names (or None for any), got {allowed_hosts!r}")
    limiter = RateLimiter(participants_per_minute, participants_per_minute_per_client)
    settings = {
        "conditions": list(conds),
        "n_pairs": n_pairs,
        "seed": seed,
        "comprehension_check": comprehension_check,
        "counterbalance": counterbalance,
        "completion_code": completion_code,
        "completion_url": completion_url,
    }
    if isinstance(pairs, QueuePairs):
        store.init_study(db_path, queue_config(pairs.board, pairs.length, **settings), None, None)
    else:
        config = {
            "board": pairs.board.to_strings(),
            "board_name": pairs.board.name,
            "segment_length": pairs.length,
            "n_pool": len(pairs),
            "pairs_source": pairs_source,
            **settings,
        }
        store.init_study(db_path, config, pairs.first, pairs.second)
    # One idle connection held for the app's lifetime: without it SQLite checkpoints and resets the WAL
    # each time the last per-request connection closes (an fsync per request).
    keeper = store.connect(db_path)
    store.read_config(keeper)
    study = Study(
        Path(db_path),
        pairs,
        conds,
        token,
        n_pairs,
        seed,
        comprehension_check,
        counterbalance,
        completion_code,
        completion_url,
        queue,
    )

    app = StudyFlask(__name__)
    app.config.update(
        MAX_CONTENT_LENGTH=max_content_length,
        MAX_FORM_MEMORY_SIZE=max_content_length,
    )
    app.json.sort_keys = False  # type: ignore[attr-defined]
    app.extensions["elicitation"] = study
    app.extensions["elicitation_keeper"] = keeper
    app.extensions["elicitation_limiter"] = limiter
    app.extensions["elicitation_hosts"] = allowed_hosts
    app.extensions["elicitation_links"] = ExportLinks(token)
    _register(app)
    return app


# --------------------------------------------------------------------------- helpers


def _study() -> Study:
    from flask import current_app

    return current_app.extensions["elicitation"]  # type: ignore[no-any-return]


def _db() -> sqlite3.Connection:
    if "db" not in g:
        g.db = store.connect(_study().db_path)
    return g.db  # type: ignore[no-any-return]


def _wants_json() -> bool:
    return request.path.startswith("/api/")


def _error(status: int, message: str, headers: dict[str, str] | None = None) -> Response:
    if _wants_json():
        resp = jsonify(error=message, status=status)
    else:
        resp = Response(render_template("error.html", status=status, message=message), mimetype="text/html")
    resp.status_code = status
    resp.headers.update(headers or {})
    return resp


def _json_body(*, empty_ok: bool = False) -> dict[str, Any]:
    """The request body as a JSON object (size and nesting bounded before parsing), or 415/400."""
    if request.mimetype != "application/json":
        raise Refused(415, "send the body as JSON with the header Content-Type: application/json")
    raw = request.get_data(cache=True)
    if empty_ok and not raw.strip():
        return {}
    # The body is at most MAX_CONTENT_LENGTH bytes (413 beyond, see _guard), so at most as many characters.
    try:
        data = loads_json(
            raw,
            "the request body",
            max_chars=int(_app().config["MAX_CONTENT_LENGTH"]),
            max_depth=MAX_JSON_DEPTH,
        )
    except ValueError as e:
        raise Refused(400, str(e)) from None
    if not isinstance(data, dict):
        raise Refused(400, f"the request body: expected a JSON object, got a JSON {type(data).__name__}")
    return data


def _app() -> Flask:
    from flask import current_app

    return current_app  # type: ignore[return-value]


def _has_researcher_token() -> bool:
    given = request.args.get("token", "")
    auth = request.headers.get("Authorization", "")
    if auth.startswith("Bearer "):
        given = auth[len("Bearer ") :]
    return bool(given) and hmac.compare_digest(given.encode(), _study().token.encode())


def _check_researcher() -> None:
    """403 unless the request carries the start-up token."""
    if not _has_researcher_token():
        raise Refused(403, "this page needs the researcher token given when the server started")


def _links() -> ExportLinks:
    return _app().extensions["elicitation_links"]  # type: ignore[no-any-return]


def _export_link(links: ExportLinks, condition: str) -> str:
    q = links.sign(condition)
    return url_for("export", condition=condition, expires=q["expires"], sig=q["sig"])


def _netloc(url: str) -> str | None:
    """``host[:port]`` of an absolute http(s) URL, lower-case, default port dropped; else ``None``."""
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError:
        return None
    if parts.scheme not in ("http", "https") or not parts.hostname:
        return None
    host = parts.hostname.lower()
    if ":" in host:
        host = f"[{host}]"
    default = 443 if parts.scheme == "https" else 80
    return host if port in (None, default) else f"{host}:{port}"


_HOST = re.compile(r"(\[[0-9a-fA-F:.]+\]|[A-Za-z0-9.-]+)(?::[0-9]{1,5})?")


def host_allowed(host_header: str, allowed: Sequence[str]) -> bool:
    """Whether a ``Host`` header (``name[:port]``, IPv6 in brackets) names one of ``allowed`` (port
    ignored, case-insensitive; ``.example.org`` also matches its subdomains)."""
    m = _HOST.fullmatch(host_header)
    if m is None:
        return False
    name = m.group(1).lower()
    for ref in (a.lower() for a in allowed):
        if name == ref or (ref.startswith(".") and (name == ref[1:] or name.endswith(ref))):
            return True
    return False


def _check_host() -> None:
    allowed = _app().extensions["elicitation_hosts"]
    if allowed is not None and not host_allowed(request.headers.get("Host", ""), allowed):
        raise Refused(400, "the Host header names a host this server does not serve (see --allowed-host)")


def _check_same_origin() -> None:
    """403 for a state-changing request that a foreign page made the browser send.

    Browsers send ``Origin`` with every POST (and ``Referer`` under this app's ``same-origin``
    referrer policy); either, when present, must name this server (the request's ``Host``). ``Origin:
    null`` (sandboxed frames, privacy redirects) is refused. Scripts and command-line clients send
    neither and are not a cross-site threat.
    """
    host = request.host.lower()
    if host.endswith(":80") or host.endswith(":443"):
        host = host.rsplit(":", 1)[0]
    for header in ("Origin", "Referer"):
        value = request.headers.get(header)
        if value is None:
            continue
        if _netloc(value) != host:
            raise Refused(
                403,
                f"refused: this request comes from another site ({header}: {value[:100]}); "
                "open the study from its own link",
            )
        return


def _client_address() -> str:
    return request.remote_addr or "-"


def _check_rate_limit() -> None:
    wait = _app().extensions["elicitation_limiter"].acquire(_client_address())
    if wait is not None:
        raise Refused(
            429,
            "too many new participants right now; please try again in a moment",
            headers={"Retry-After": retry_after_header(wait)},
        )


def _completion_url(code: str) -> str | None:
    url = _study().completion_url
    return None if url is None else url.replace(COMPLETION_CODE_PLACEHOLDER, quote(code, safe=""))


def _pair_view(pair_id: int, swapped: bool, condition: str) -> dict[str, Any]:
    """Both sides of one pair as the template needs them: SVG and the condition's numbers."""
    pool = _study().pool
    first, second, first_stats, second_stats = pool.pair(_db(), pair_id)
    sides = []
    order = [(second, second_stats), (first, first_stats)]
    if not swapped:
        order.reverse()
    for name, (segs, stats) in zip(("left", "right"), order):
        rows: list[tuple[str, str]] = []
        if condition == "sum-of-rewards":
            rows = [("SCORE", money(stats.partial_return[0]))]
        elif condition == "regret":
            rows = [
                ("BEST POSSIBLE SCORE FROM START", money(stats.value_start[0])),
                (
                    f"BEST POSSIBLE SCORE GIVEN THESE {pool.length} STEPS",
                    money(stats.best_given_steps[0]),
                ),
                ("OPPORTUNITY COST", plain_money(stats.regret[0])),
            ]
        svg = board_svg(
            pool.board,
            segs.states[0],
            segs.actions[0],
            uid=f"{name}-board",
            title=f"the {name} drive",
        )
        sides.append(
            {
                "name": name,
                "svg": Markup(svg),
                "rows": rows,
                "states": segs.states[0].tolist(),
                "actions": segs.actions[0].tolist(),
            }
        )
    return {"pair_id": pair_id, "sides": sides}


def _legend() -> list[tuple[Markup, str]]:
    items = [
        ("BLANK", "Road: each move costs $1 of gas"),
        ("MUD", "Mud: a move into mud costs $2"),
        ("COIN", "Coin: +$1 (the move there still costs its gas)"),
        ("ROADBLOCK", "Road block: an extra $1 (so $2 in all)"),
        ("GOAL", "Destination: +$50, the delivery ends"),
        ("SHEEP", "Sheep: −$50, the delivery ends"),
        ("HOUSE", "House: the car cannot drive into it"),
    ]
    return [(Markup(legend_icon(k, 34)), text) for k, text in items]


def _path_legend() -> list[tuple[Markup, str]]:
    items = [
        ("start", "where the drive starts"),
        ("path", "each move, numbered in order"),
        ("bump", "a move into a house or off the map: the car stays put (and pays the gas)"),
        ("end", "where the drive ends"),
    ]
    return [(Markup(legend_icon(k, 34)), text) for k, text in items]


def _is_ascii_digits(text: str) -> bool:
    """``0-9`` only (``str.isdigit`` also accepts ``"²"``, which ``int`` then rejects)."""
    return text.isascii() and text.isdigit()


def _external_id(value: object, name: str = "external_id") -> str | None:
    if value is None or value == "":
        return None
    if not isinstance(value, str) or len(value) > store.MAX_EXTERNAL_ID_CHARS or not value.isprintable():
        raise Refused(
            400, f"{name} must be printable text of at most {store.MAX_EXTERNAL_ID_CHARS} characters"
        )
    return value


def _platform_ids(source: Any) -> dict[str, str | None]:
    """The platform ids of a new participant from ``source`` (the start form or a JSON body)."""
    return {field: _external_id(source.get(field), field) for field in PLATFORM_FIELDS}


def _new_participant(ids: dict[str, str | None]) -> store.Participant:
    s = _study()
    _check_rate_limit()
    return store.create_participant(
        _db(),
        conditions=s.conditions,
        n_pool=len(s.pool) if isinstance(s.pool, PairPool) else 0,
        n_pairs=0 if s.queue else s.n_pairs,  # a queue study assigns pairs one at a time (next_pair)
        seed=s.seed,
        counterbalance=s.counterbalance,
        check_required=s.comprehension_check,
        completion_code=s.completion_code,
        **ids,
    )


def _participant_state(p: store.Participant) -> dict[str, Any]:
    items = store.assignments(_db(), p)
    return {
        "participant": p.token,
        "condition": p.condition,
        "check_required": _study().comprehension_check and not p.check_passed,
        "pairs": [a.pair_id for a in items],
        "answered": {str(a.pair_id): a.choice for a in items if a.choice is not None},
        "remaining": (
            _study().n_pairs - sum(a.choice is not None for a in items)
            if _study().queue
            else sum(a.choice is None for a in items)
        ),
    }


NextPair = tuple[store.Assignment | str, int, int]
"""``(assignment, or "done" / "waiting", pairs answered, pairs in all)``."""


def _next(p: store.Participant) -> NextPair:
    """The pair the participant answers now, or ``"done"``, or ``"waiting"`` (a queue study whose loop
    has no open pair for them)."""
    s, db = _study(), _db()
    if s.queue:
        a, answered = next_pair(db, p, s.n_pairs, s.seed, s.counterbalance)
        return a, answered, s.n_pairs
    items = store.assignments(db, p)
    todo = [a for a in items if a.choice is None]
    return (todo[0] if todo else "done"), len(items) - len(todo), len(items)


# --------------------------------------------------------------------------- routes


def _close(_exc: BaseException | None) -> None:
    db = g.pop("db", None)
    if db is not None:
        db.close()


def _refused(e: Refused) -> Response:
    return _error(e.status, e.message, e.headers)


def _busy(e: sqlite3.OperationalError) -> Response:
    # e.g. "database is locked" after the busy timeout; the transaction was rolled back.
    _app().logger.warning("database error: %s", e)
    return _error(503, "the study database is busy; nothing was stored, please try again")


def _http(e: HTTPException) -> Response:
    messages = {413: f"the request body is larger than {_app().config['MAX_CONTENT_LENGTH']} bytes"}
    return _error(e.code or 500, messages.get(e.code or 0, e.description or e.name))


def _headers(resp: Response) -> Response:
    resp.headers.setdefault(
        "Content-Security-Policy",
        "default-src 'self'; img-src 'self' data:; style-src 'self'; script-src 'self'; "
        "form-action 'self'; frame-ancestors 'none'; base-uri 'none'",
    )
    resp.headers["X-Content-Type-Options"] = "nosniff"
    resp.headers["X-Frame-Options"] = "DENY"
    # Links carry tokens: no Referer to other sites. Same-origin requests keep theirs, and so keep a
    # real Origin on form posts (under "no-referrer" browsers send "Origin: null").
    resp.headers["Referrer-Policy"] = "same-origin"
    if request.endpoint != "static":
        resp.headers["Cache-Control"] = "no-store"
    return resp


def _guard() -> None:
    _check_host()
    if request.method not in ("GET", "HEAD", "OPTIONS"):
        _check_same_origin()
    # A body without Content-Length (chunked) is cut at MAX_CONTENT_LENGTH by werkzeug without an
    # error; read it here and answer 413 if anything is left, instead of parsing a truncated body.
    # (waitress buffers chunked bodies and sets Content-Length itself; other servers may not.)
    if request.method == "POST" and request.content_length is None:
        request.get_data(cache=True, parse_form_data=True)
        request.stream.read(1)  # raises RequestEntityTooLarge if the limit was reached


def healthz() -> Response:
    return jsonify(ok=True)


def index() -> str:
    ids = {}
    for field, (name, platform_name) in PLATFORM_FIELDS.items():
        value = request.args.get(name) or request.args.get(platform_name) or ""
        ids[field] = value if len(value) <= store.MAX_EXTERNAL_ID_CHARS and value.isprintable() else ""
    return render_template("index.html", ids=ids, n_pairs=_study().n_pairs)


def start() -> Response:
    p = _new_participant(_platform_ids(request.form))
    return redirect(url_for("instructions", token=p.token), code=303)  # type: ignore[return-value]


def instructions(token: str) -> str:
    p = store.find_participant(_db(), token)
    s = _study()
    return render_template(
        "instructions.html",
        p=p,
        length=s.pool.length,
        legend=_legend(),
        path_legend=_path_legend(),
        board=Markup(board_svg(s.pool.board, uid="map", title="the town map")),
        check=s.comprehension_check and not p.check_passed,
        n_pairs=s.n_pairs,
    )


def participant(token: str) -> str:
    db = _db()
    p = store.find_participant(db, token)
    s = _study()
    if s.comprehension_check and not p.check_passed:
        return render_template("check.html", p=p, questions=QUESTIONS, wrong=[], given={})
    a, answered, total = _next(p)
    if a == "done":
        return render_template(
            "done.html", p=p, n=answered, completion_url=_completion_url(p.completion_code)
        )
    if not isinstance(a, store.Assignment):
        return render_template("wait.html", p=p, answered=answered, total=total)
    return render_template(
        "pair.html",
        p=p,
        view=_pair_view(a.pair_id, a.swapped, p.condition),
        number=answered + 1,
        total=total,
        choices=[(c, CHOICE_LABELS[c]) for c in CHOICES],
        legend=_legend(),
        length=s.pool.length,
    )


def check(token: str) -> Response | str:
    db = _db()
    p = store.find_participant(db, token)
    if not _study().comprehension_check or p.check_passed:
        return redirect(url_for("participant", token=token), code=303)  # type: ignore[return-value]
    given = {q.key: request.form.get(q.key, "") for q in QUESTIONS}
    wrong = grade(given)
    store.record_check(db, p, passed=not wrong)
    if wrong:
        return render_template("check.html", p=p, questions=QUESTIONS, wrong=wrong, given=given)
    return redirect(url_for("participant", token=token), code=303)  # type: ignore[return-value]


def answer_form(token: str) -> Response:
    raw_pair = request.form.get("pair", "")
    if not _is_ascii_digits(raw_pair) or len(raw_pair) > 9:
        raise Refused(400, "pair must be an integer pair id")
    raw_ms = request.form.get("response_ms", "")
    ms: int | None = int(raw_ms) if _is_ascii_digits(raw_ms) and len(raw_ms) <= 9 else None
    store.record_answer(
        _db(),
        token,
        int(raw_pair),
        request.form.get("choice"),
        ms,
        check_required=_study().comprehension_check,
        queue=_study().queue,
    )
    return redirect(url_for("participant", token=token), code=303)  # type: ignore[return-value]


# --------------------------------------------------------------------------- JSON API
def api_new_participant() -> tuple[Response, int]:
    body = _json_body(empty_ok=True)
    unknown = set(body) - set(PLATFORM_FIELDS)
    if unknown:
        raise Refused(400, f"unknown fields {sorted(unknown)}; expected {sorted(PLATFORM_FIELDS)}")
    p = _new_participant(_platform_ids(body))
    return jsonify(_participant_state(p)), 201


def api_participant(token: str) -> Response:
    return jsonify(_participant_state(store.find_participant(_db(), token)))


def api_next(token: str) -> Response:
    """``{"status": "pair", "pair", "number", "total", "left", "right"}`` (each side its states and
    actions as drawn), or ``{"status": "check" | "done" | "waiting", ...}``."""
    p = store.find_participant(_db(), token)
    s = _study()
    if s.comprehension_check and not p.check_passed:
        return jsonify(status="check")
    a, answered, total = _next(p)
    if not isinstance(a, store.Assignment):
        return jsonify(status=a, answered=answered, total=total)
    view = _pair_view(a.pair_id, a.swapped, p.condition)
    sides = {side["name"]: {"states": side["states"], "actions": side["actions"]} for side in view["sides"]}
    return jsonify(status="pair", pair=a.pair_id, number=answered + 1, total=total, **sides)


def api_answer() -> tuple[Response, int]:
    body = _json_body()
    unknown = set(body) - {"participant", "pair", "choice", "response_ms"}
    if unknown:
        raise Refused(400, f"unknown fields {sorted(unknown)}")
    p, answer_id = store.record_answer(
        _db(),
        body.get("participant"),
        body.get("pair"),
        body.get("choice"),
        body.get("response_ms"),
        check_required=_study().comprehension_check,
        queue=_study().queue,
    )
    return jsonify(answer_id=answer_id, pair=body["pair"], choice=body["choice"], condition=p.condition), 201


# --------------------------------------------------------------------------- researcher
def api_summary() -> Response:
    _check_researcher()
    counts = store.summary(_db())
    if _study().queue:
        counts["queue"] = queue_summary(_db())
    return jsonify(counts)


def summary() -> str:
    _check_researcher()
    s = _study()
    links = _links()
    return render_template(
        "summary.html",
        counts=store.summary(_db()),
        titles=CONDITION_TITLES,
        conditions=CONDITIONS,
        choices=[(c, CHOICE_LABELS[c]) for c in CHOICES],
        study=s,
        export_links={c: _export_link(links, c) for c in CONDITIONS},
        link_minutes=links.ttl_s // 60,
        queue=queue_summary(_db()) if s.queue else None,
    )


def export(condition: str) -> Response:
    signed = _links().verify(condition, request.args.get("expires", ""), request.args.get("sig", ""))
    if not signed and not _has_researcher_token():
        raise Refused(
            403,
            "this download needs the researcher token, or a fresh link from the summary page "
            "(links expire after a few minutes)",
        )
    if condition not in CONDITIONS:
        abort(404)
    from elicitation.export import condition_dataset

    ds = condition_dataset(_study().db_path, condition)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"{condition}.npz"
        ds.save(path)
        data = path.read_bytes()
    return Response(
        data,
        mimetype="application/octet-stream",
        headers={"Content-Disposition": f'attachment; filename="{condition}.npz"'},
    )


_ROUTES: tuple[tuple[str, str, Callable[..., Any]], ...] = (
    ("GET", "/healthz", healthz),
    ("GET", "/", index),
    ("POST", "/start", start),
    ("GET", "/p/<token>/instructions", instructions),
    ("GET", "/p/<token>", participant),
    ("POST", "/p/<token>/check", check),
    ("POST", "/p/<token>/answer", answer_form),
    ("POST", "/api/participants", api_new_participant),
    ("GET", "/api/participants/<token>", api_participant),
    ("GET", "/api/participants/<token>/next", api_next),
    ("POST", "/api/answers", api_answer),
    ("GET", "/api/summary", api_summary),
    ("GET", "/summary", summary),
    ("GET", "/export/<condition>.npz", export),
)
"""``(method, rule, view)``: the endpoint of each view is its function name (``url_for("participant")``)."""


def _register(app: Flask) -> None:
    app.teardown_appcontext(_close)
    app.register_error_handler(Refused, _refused)
    app.register_error_handler(sqlite3.OperationalError, _busy)
    app.register_error_handler(HTTPException, _http)
    app.after_request(_headers)
    app.before_request(_guard)
    for method, rule, view in _ROUTES:
        app.add_url_rule(rule, view_func=view, methods=[method])
