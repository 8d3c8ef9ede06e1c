"""The app's defences with Flask's test client (the real server is in test_elicit_server.py): answers in
order, Origin/Referer/Host checks, rate-limited participant creation, signed export links, the
completion code and redirect, and the pure helpers behind them (bounded JSON, token buckets,
redaction)."""

from __future__ import annotations

import json
import re
import sqlite3

import pytest
from elicit_helpers import TOKEN, count, rows
from hypothesis import given, settings
from hypothesis import strategies as st

from elicitation.links import ExportLinks
from elicitation.ratelimit import RateLimiter, retry_after_header
from elicitation.server import redact
from rlhf.io import json_depth, loads_json

# --------------------------------------------------------------------------- answers in order


def _new(client):
    r = client.post("/api/participants", json={})
    assert r.status_code == 201, r.get_json()
    return r.get_json()


def _answer(client, p, pair, choice="left"):
    return client.post("/api/answers", json={"participant": p["participant"], "pair": pair, "choice": choice})


def test_answers_are_accepted_only_in_the_order_shown(make_app, db_path):
    client = make_app(comprehension_check=False, n_pairs=6).test_client()
    p = _new(client)
    pairs = p["pairs"]
    assert _answer(client, p, pairs[0]).status_code == 201
    for k in (2, 5):  # the 0, 2, 5, … with 1, 3, 4 still open
        r = _answer(client, p, pairs[k])
        assert r.status_code == 409
        msg = r.get_json()["error"]
        assert f"pair {pairs[1]} (number 2) must be answered first" in msg and f"number {k + 1}" in msg
    assert rows(db_path, "SELECT pair_id FROM answers") == [(pairs[0],)]
    for k in range(1, 6):
        assert _answer(client, p, pairs[k]).status_code == 201
    assert _answer(client, p, pairs[3]).status_code == 409  # a repeat is still "already answered"
    assert "already been answered" in _answer(client, p, pairs[3]).get_json()["error"]
    assert [r[0] for r in rows(db_path, "SELECT pair_id FROM answers ORDER BY id")] == pairs


def test_the_form_flow_is_held_to_the_same_order(make_app, db_path):
    client = make_app(comprehension_check=False, n_pairs=3).test_client()
    tok = client.post("/start").headers["Location"].split("/")[2]
    pairs = client.get(f"/api/participants/{tok}").get_json()["pairs"]
    r = client.post(f"/p/{tok}/answer", data={"pair": str(pairs[2]), "choice": "left"})
    assert r.status_code == 409 and b"must be answered first" in r.data
    assert count(db_path) == 0
    page = client.get(f"/p/{tok}").data.decode()
    assert f'name="pair" value="{pairs[0]}"' in page  # the page offers the first open pair


# --------------------------------------------------------------------------- Origin / Referer / Host


@pytest.fixture
def client(make_app):
    return make_app(comprehension_check=False).test_client()


@pytest.mark.parametrize(
    "headers",
    [
        {"Origin": "http://evil.example"},
        {"Origin": "null"},
        {"Origin": "http://localhost:8001"},  # another port is another origin
        {"Origin": "http://localhost.evil.example"},
        {"Referer": "http://evil.example/page"},
        {"Referer": "not a url"},
        {"Origin": "http://evil.example", "Referer": "http://localhost/"},
    ],
)
def test_state_changing_requests_from_foreign_pages_are_refused(client, db_path, headers):
    before = count(db_path, "participants")
    r = client.post("/api/participants", json={}, headers=headers)
    assert r.status_code == 403 and "another site" in r.get_json()["error"]
    assert client.post("/start", headers=headers).status_code == 403
    assert count(db_path, "participants") == before


def test_same_origin_and_header_less_requests_are_accepted(client, db_path):
    assert (
        client.post("/api/participants", json={}, headers={"Origin": "http://localhost"}).status_code == 201
    )
    assert (
        client.post("/api/participants", json={}, headers={"Origin": "http://LOCALHOST:80"}).status_code
        == 201
    )
    assert client.post("/start", headers={"Referer": "http://localhost/?PROLIFIC_PID=x"}).status_code == 303
    assert client.post("/api/participants", json={}).status_code == 201  # a script: no Origin, no Referer
    p = _new(client)
    r = client.post(
        "/api/answers",
        json={"participant": p["participant"], "pair": p["pairs"][0], "choice": "left"},
        headers={"Origin": "http://evil.example"},
    )
    assert r.status_code == 403 and count(db_path) == 0


def test_hosts_outside_the_allow_list_are_refused(make_app, db_path):
    client = make_app(comprehension_check=False).test_client()
    for host in ("evil.example", "localhost.evil.example", "10.0.0.1:8000"):
        r = client.get("/", headers={"Host": host})
        assert r.status_code == 400 and b"Host" in r.data
        r = client.post("/api/participants", json={}, headers={"Host": host})
        assert r.status_code == 400 and "Host" in r.get_json()["error"]
    assert count(db_path, "participants") == 0
    for host in ("localhost", "127.0.0.1:8000", "[::1]:8000"):
        assert client.get("/", headers={"Host": host}).status_code == 200
    named = make_app(
        comprehension_check=False, allowed_hosts=("study.example.org", ".lab.example")
    ).test_client()
    assert named.get("/", headers={"Host": "study.example.org:8443"}).status_code == 200
    assert named.get("/", headers={"Host": "pc7.lab.example"}).status_code == 200
    assert named.get("/", headers={"Host": "localhost"}).status_code == 400
    anyhost = make_app(comprehension_check=False, allowed_hosts=None).test_client()
    assert anyhost.get("/", headers={"Host": "whatever.example"}).status_code == 200


# --------------------------------------------------------------------------- rate limit


def test_participant_creation_is_rate_limited_per_client_and_globally(make_app, db_path):
    app = make_app(comprehension_check=False, participants_per_minute=5, participants_per_minute_per_client=2)
    client = app.test_client()
    a = {"REMOTE_ADDR": "192.0.2.1"}
    assert client.post("/api/participants", json={}, environ_base=a).status_code == 201
    assert client.post("/start", environ_base=a).status_code == 303
    r = client.post("/api/participants", json={}, environ_base=a)
    assert r.status_code == 429 and "try again" in r.get_json()["error"]
    assert int(r.headers["Retry-After"]) >= 1
    assert client.post("/start", environ_base=a).status_code == 429
    assert count(db_path, "participants") == 2
    # other clients have their own buckets, until the global one is empty
    assert (
        client.post("/api/participants", json={}, environ_base={"REMOTE_ADDR": "192.0.2.2"}).status_code
        == 201
    )
    assert (
        client.post("/api/participants", json={}, environ_base={"REMOTE_ADDR": "192.0.2.3"}).status_code
        == 201
    )
    assert (
        client.post("/api/participants", json={}, environ_base={"REMOTE_ADDR": "192.0.2.4"}).status_code
        == 201
    )
    r = client.post("/api/participants", json={}, environ_base={"REMOTE_ADDR": "192.0.2.5"})
    assert r.status_code == 429 and count(db_path, "participants") == 5
    # answering is not limited
    unlimited = make_app(
        comprehension_check=False, participants_per_minute=0, participants_per_minute_per_client=0
    )
    c2 = unlimited.test_client()
    assert all(c2.post("/api/participants", json={}).status_code == 201 for _ in range(30))


def test_token_bucket_refills_at_its_rate_and_reports_the_wait():
    now = [1000.0]
    limiter = RateLimiter(per_minute=6, per_client_per_minute=2, clock=lambda: now[0])
    assert limiter.acquire("a") is None and limiter.acquire("a") is None
    wait = limiter.acquire("a")
    assert wait == pytest.approx(30.0)  # 2 per minute: one token every 30 s
    assert retry_after_header(wait) == "30" and retry_after_header(0.01) == "1"
    now[0] += 29.0
    assert limiter.acquire("a") == pytest.approx(1.0)
    now[0] += 1.0
    assert limiter.acquire("a") is None
    for c in "bcdef":  # the global bucket (refilled to its cap of 6) is down to 0
        assert limiter.acquire(c) is None
    assert limiter.acquire("g") == pytest.approx(10.0)  # 6 per minute: one token every 10 s
    now[0] += 600.0
    assert [limiter.acquire(c) for c in "ghijklm"] == [None] * 6 + [pytest.approx(10.0)]  # capped at 6
    with pytest.raises(ValueError, match="per_minute"):
        RateLimiter(-1, 2)


def test_forgotten_clients_cannot_exceed_the_global_limit():
    now = [0.0]
    limiter = RateLimiter(per_minute=10, per_client_per_minute=1, clock=lambda: now[0], max_clients=3)
    allowed = sum(limiter.acquire(f"client-{i}") is None for i in range(100))
    assert allowed == 10


# --------------------------------------------------------------------------- signed export links


def _links_in(html: str) -> dict[str, str]:
    return {cond: href for href, cond in re.findall(r'href="(/export/([a-z-]+)\.npz\?[^"]+)"', html)}


def test_summary_opened_with_a_bearer_header_gives_working_export_links(client, db_path):
    p = _new(client)
    assert _answer(client, p, p["pairs"][0], "right").status_code == 201
    page = client.get("/summary", headers={"Authorization": f"Bearer {TOKEN}"})
    assert page.status_code == 200
    html = page.data.decode()
    assert TOKEN not in html
    links = {cond: href.replace("&amp;", "&") for cond, href in _links_in(html).items()}
    assert set(links) == {"no-stats", "sum-of-rewards", "regret"}
    r = client.get(links[p["condition"]])  # no token, no header: the link alone
    assert r.status_code == 200 and r.data[:2] == b"PK"
    other = next(c for c in links if c != p["condition"])
    tampered = links[p["condition"]].replace(f"/export/{p['condition']}.npz", f"/export/{other}.npz")
    assert client.get(tampered).status_code == 403  # a link opens its own file only
    sig = links[p["condition"]].split("sig=")[1]
    bad = links[p["condition"]].replace(sig, ("0" if sig[0] != "0" else "1") + sig[1:])
    assert client.get(bad).status_code == 403
    later = re.sub(r"expires=(\d+)", lambda m: f"expires={int(m.group(1)) + 3600}", links[p["condition"]])
    assert client.get(later).status_code == 403  # cannot be extended
    assert client.get(links[p["condition"]].split("?")[0]).status_code == 403
    assert client.get(f"/summary?token={TOKEN}").data.decode().count(TOKEN) == 0


def test_export_links_expire():
    past = ExportLinks(TOKEN, ttl_s=60, clock=lambda: 1_000_000.0)
    q = past.sign("regret")
    assert past.verify("regret", q["expires"], q["sig"])
    assert not past.verify("no-stats", q["expires"], q["sig"])
    now = ExportLinks(TOKEN, ttl_s=60, clock=lambda: 1_000_061.0)
    assert not now.verify("regret", q["expires"], q["sig"])
    assert not ExportLinks("another-token-0123456789", clock=lambda: 1_000_000.0).verify(
        "regret", q["expires"], q["sig"]
    )
    for expires, sig in (("", q["sig"]), ("１２", q["sig"]), (q["expires"], "x" * 64), (q["expires"], "")):
        assert not past.verify("regret", expires, sig)


# --------------------------------------------------------------------------- completion and platform ids


PROLIFIC = "https://app.prolific.com/submissions/complete?cc={completion_code}"


def test_completion_code_and_redirect_to_the_platform(make_app, db_path):
    app = make_app(comprehension_check=False, n_pairs=2, completion_code="C1ABCD23", completion_url=PROLIFIC)
    client = app.test_client()
    index = client.get("/?PROLIFIC_PID=pid-1&STUDY_ID=study-2&SESSION_ID=session-3").data.decode()
    for name, value in (
        ("external_id", "pid-1"),
        ("external_study_id", "study-2"),
        ("external_session_id", "session-3"),
    ):
        assert f'name="{name}" value="{value}"' in index
    form = {"external_id": "pid-1", "external_study_id": "study-2", "external_session_id": "session-3"}
    tok = client.post("/start", data=form).headers["Location"].split("/")[2]
    for pair in client.get(f"/api/participants/{tok}").get_json()["pairs"]:
        assert client.post(f"/p/{tok}/answer", data={"pair": str(pair), "choice": "same"}).status_code == 303
    done = client.get(f"/p/{tok}").data.decode()
    url = "https://app.prolific.com/submissions/complete?cc=C1ABCD23"
    assert 'id="completion-code">C1ABCD23<' in done
    assert f'<a class="button primary" id="completion-link" href="{url}">' in done
    assert f'<meta http-equiv="refresh" content="5; url={url}">' in done
    assert rows(
        db_path,
        "SELECT external_id, external_study_id, external_session_id, completion_code FROM participants",
    ) == [("pid-1", "study-2", "session-3", "C1ABCD23")]


def test_without_a_study_code_each_participant_gets_their_own(make_app, db_path):
    client = make_app(comprehension_check=False, n_pairs=1).test_client()
    codes = set()
    for _ in range(3):
        p = client.post(
            "/api/participants", json={"external_study_id": "s", "external_session_id": "t"}
        ).get_json()
        assert _answer(client, p, p["pairs"][0]).status_code == 201
        done = client.get(f"/p/{p['participant']}").data.decode()
        assert "completion-link" not in done and "refresh" not in done
        codes.add(re.search(r'id="completion-code">([0-9A-F]{8})<', done).group(1))
    assert len(codes) == 3
    assert rows(db_path, "SELECT DISTINCT external_study_id, external_session_id FROM participants") == [
        ("s", "t")
    ]
    r = client.post("/api/participants", json={"STUDY_ID": "x"})
    assert r.status_code == 400 and "unknown fields" in r.get_json()["error"]


@pytest.mark.parametrize(
    "code, url",
    [
        ("has space", None),
        ("x" * 65, None),
        ("", None),
        (None, "javascript:alert(1)"),
        (None, "app.prolific.com/submissions/complete"),
        (None, "https://example.org/a b"),
        (None, "https://example.org/\x00"),
    ],
)
def test_bad_completion_settings_are_refused(make_app, code, url):
    with pytest.raises(ValueError, match="completion"):
        make_app(completion_code=code, completion_url=url)


def test_a_database_of_the_first_schema_is_upgraded_in_place(make_app, db_path):
    make_app()
    conn = sqlite3.connect(db_path)
    conn.execute("ALTER TABLE participants DROP COLUMN external_study_id")
    conn.execute("ALTER TABLE participants DROP COLUMN external_session_id")
    conn.execute("UPDATE study SET value = '1' WHERE key = 'schema_version'")
    conn.commit()
    conn.close()
    client = make_app(comprehension_check=False).test_client()
    assert client.post("/api/participants", json={"external_session_id": "s"}).status_code == 201
    assert rows(db_path, "SELECT value FROM study WHERE key = 'schema_version'") == [("3",)]
    assert rows(db_path, "SELECT external_session_id FROM participants") == [("s",)]


# --------------------------------------------------------------------------- pure helpers


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.text(alphabet='[]{}"\\ab,:'),
    lambda children: (
        st.lists(children, max_size=3) | st.dictionaries(st.text(alphabet='[]{}"ab'), children, max_size=3)
    ),
    max_leaves=20,
)


def _depth(v) -> int:
    if isinstance(v, list):
        return 1 + max((_depth(x) for x in v), default=0)
    if isinstance(v, dict):
        return 1 + max((_depth(x) for x in v.values()), default=0)
    return 0


@settings(max_examples=200, deadline=None)
@given(json_values)
def test_nesting_depth_is_exact_for_json_and_ignores_brackets_in_strings(value):
    text = json.dumps(value)
    assert json_depth(text) == _depth(value)
    assert loads_json(text, "body", max_chars=10**6, max_depth=_depth(value)) == value
    assert loads_json(text.encode(), "body", max_chars=10**6, max_depth=_depth(value)) == value
    if _depth(value) > 0:
        with pytest.raises(ValueError, match=rf"^body: JSON nested {_depth(value)} levels deep"):
            loads_json(text.encode(), "body", max_chars=10**6, max_depth=_depth(value) - 1)


@pytest.mark.parametrize(
    "data, max_chars, message",
    [
        (b"[" * 100_000, 10**6, r"JSON nested 100000 levels deep, more than the limit of 10$"),
        (b"[" * 100_000, 1000, r"100,000 bytes, more than JSON text within the limit of 1,000 characters"),
        (b"[" * 2000, 1000, r"JSON text of 2,000 characters, more than the limit of 1,000$"),
        (
            b'"[[[[' + b"[" * 50,
            1000,
            r"JSON nested 54 levels deep",
        ),  # an unterminated string's brackets count
        (b"\xff", 1000, r"not UTF-8 text \(invalid start byte at byte 0\)$"),
        (b"[NaN]", 1000, r"not valid JSON \(NaN is not a JSON number\)$"),
        (b"[Infinity]", 1000, r"not valid JSON \(Infinity is not a JSON number\)$"),
        (b"{", 1000, r"not valid JSON \(Expecting property name .* at line 1 column 2\)$"),
        (b"1" * 5000, 10**6, r"not valid JSON \(Exceeds the limit"),  # an integer longer than Python converts
    ],
)
def test_loads_json_refuses_request_bodies_with_one_line(data, max_chars, message):
    with pytest.raises(ValueError, match="^body: " + message) as e:
        loads_json(data, "body", max_chars=max_chars, max_depth=10)
    assert "\n" not in str(e.value)


def test_redaction_hides_tokens_in_paths_queries_and_headers():
    assert redact("/p/AbC_-12345/answer") == "/p/[redacted]/answer"
    assert redact("/p/AbC") == "/p/[redacted]"
    assert redact("/api/participants/XyZ?x=1") == "/api/participants/[redacted]?x=[redacted]"
    assert redact("/summary?token=s3cret&a=b") == "/summary?token=[redacted]&a=[redacted]"
    assert (
        redact("/export/regret.npz?expires=1&sig=abc")
        == "/export/regret.npz?expires=[redacted]&sig=[redacted]"
    )
    assert (
        redact('GET "/api/answers" Authorization: Bearer s3cret')
        == 'GET "/api/answers" Authorization: Bearer [redacted]'
    )
    assert redact("/static/style.css") == "/static/style.css"
