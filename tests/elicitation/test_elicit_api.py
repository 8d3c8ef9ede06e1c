"""The HTTP API with Flask's test client: the happy path, and every kind of bad or hostile input is
refused with a clear status while nothing is stored."""

from __future__ import annotations

import json

import pytest
from elicit_helpers import TOKEN, correct_check, count, rows

from elicitation.check import QUESTIONS


@pytest.fixture
def app(make_app):
    return make_app(comprehension_check=False)


@pytest.fixture
def client(app):
    return app.test_client()


@pytest.fixture
def participant(client):
    r = client.post("/api/participants", json={})
    assert r.status_code == 201
    return r.get_json()


def answer(client, participant, pair=None, choice="left", **extra):
    body = {
        "participant": participant["participant"],
        "pair": participant["pairs"][0] if pair is None else pair,
        "choice": choice,
        **extra,
    }
    return client.post("/api/answers", json=body)


def test_answer_is_stored_with_participant_condition_pair_choice_and_time(client, participant, db_path):
    r = answer(client, participant, choice="same", response_ms=1234)
    assert r.status_code == 201, r.get_json()
    (row,) = rows(
        db_path,
        "SELECT p.token, x.condition, x.pair_id, x.choice, x.answered_at, x.response_ms "
        "FROM answers x JOIN participants p ON p.id = x.participant_id",
    )
    assert row[0] == participant["participant"]
    assert row[1] == participant["condition"]
    assert row[2] == participant["pairs"][0]
    assert row[3] == "same"
    assert row[4].endswith("+00:00") and "T" in row[4]
    assert row[5] == 1234
    state = client.get(f"/api/participants/{participant['participant']}").get_json()
    assert state["answered"] == {str(participant["pairs"][0]): "same"}
    assert state["remaining"] == len(participant["pairs"]) - 1


def test_each_participant_gets_distinct_pairs_and_a_balanced_seeded_condition(make_app, pool):
    app = make_app(comprehension_check=False, n_pairs=10, seed=3)
    client = app.test_client()
    people = [client.post("/api/participants", json={}).get_json() for _ in range(6)]
    for p in people:
        assert len(set(p["pairs"])) == 10 and all(0 <= i < len(pool) for i in p["pairs"])
    conds = [p["condition"] for p in people]
    assert sorted(conds[:3]) == sorted(conds[3:]) == ["no-stats", "regret", "sum-of-rewards"]
    assert len({p["participant"] for p in people}) == 6
    assert len({tuple(p["pairs"]) for p in people}) == 6


def test_fixed_condition(make_app):
    client = make_app(comprehension_check=False, conditions="regret").test_client()
    assert {client.post("/api/participants", json={}).get_json()["condition"] for _ in range(4)} == {"regret"}


@pytest.mark.parametrize(
    "mutate, status",
    [
        (lambda b: b.update(pair=10_000), 404),  # unknown pair id
        (lambda b: b.update(pair=-1), 404),
        (lambda b: b.update(pair=10**30), 404),  # beyond SQLite's 64-bit integers
        (lambda b: b.update(pair=-(2**63) - 1), 404),
        (lambda b: b.update(pair="3"), 400),  # not an integer
        (lambda b: b.update(pair=True), 400),
        (lambda b: b.update(pair=1.5), 400),
        (lambda b: b.update(choice="both"), 400),  # outside the four
        (lambda b: b.update(choice="LEFT"), 400),
        (lambda b: b.update(choice=None), 400),
        (lambda b: b.update(choice=["left"]), 400),
        (lambda b: b.pop("choice"), 400),
        (lambda b: b.update(response_ms=-5), 400),
        (lambda b: b.update(response_ms="fast"), 400),
        (lambda b: b.update(extra="x"), 400),
        (lambda b: b.update(participant="A" * 24), 403),  # forged id, right shape
        (lambda b: b.update(participant=""), 403),
        (lambda b: b.update(participant=12345), 403),
        (lambda b: b.update(participant="' OR 1=1 --"), 403),
        (lambda b: b.update(participant="x" * 5000), 403),
        (lambda b: b.pop("participant"), 403),
    ],
)
def test_bad_answers_are_refused_and_nothing_is_stored(client, participant, db_path, mutate, status):
    body = {"participant": participant["participant"], "pair": participant["pairs"][0], "choice": "left"}
    mutate(body)
    before = count(db_path)
    r = client.post("/api/answers", json=body)
    assert r.status_code == status, r.get_json()
    assert r.is_json and r.get_json()["error"]
    assert count(db_path) == before


def test_a_pair_of_another_participant_is_refused(client, participant, db_path, pool):
    other = set(range(len(pool))) - set(participant["pairs"])
    r = answer(client, participant, pair=min(other))
    assert r.status_code == 404
    assert count(db_path) == 0


def test_second_answer_to_the_same_pair_is_refused(client, participant, db_path):
    assert answer(client, participant, choice="left").status_code == 201
    r = answer(client, participant, choice="right")
    assert r.status_code == 409
    assert count(db_path) == 1
    assert rows(db_path, "SELECT choice FROM answers") == [("left",)]


@pytest.mark.parametrize(
    "data, content_type",
    [
        ("{not json", "application/json"),
        ("", "application/json"),
        ("[1, 2, 3]", "application/json"),
        ('"left"', "application/json"),
        ("null", "application/json"),
        ("\xff\xfe", "application/json"),
        ('{"participant": "a", "pair": NaN, "choice": "left"}', "application/json"),
        ("[" * 5000 + "]" * 5000, "application/json"),
        ('{"a":' * 5000 + "1" + "}" * 5000, "application/json"),
        ("[" * 100_000, "application/json"),  # over the body limit too
    ],
)
def test_malformed_bodies_are_refused(client, participant, db_path, data, content_type):
    r = client.post("/api/answers", data=data, content_type=content_type)
    assert r.status_code in (400, 413)
    assert r.is_json and r.get_json()["error"]
    assert count(db_path) == 0


def test_deeply_nested_bodies_get_400_with_a_clear_message(client, participant, db_path):
    """5,000-deep JSON used to raise RecursionError (HTTP 500); it is refused before parsing."""
    deep = "[" * 5000 + "]" * 5000
    for url in ("/api/answers", "/api/participants"):
        r = client.post(url, data=deep, content_type="application/json")
        assert r.status_code == 400
        assert "nested 5000 levels deep" in r.get_json()["error"]
    assert count(db_path) == 0
    assert count(db_path, "participants") == 1  # the fixture's


@pytest.mark.parametrize(
    "content_type",
    ["text/plain", "application/x-www-form-urlencoded", "multipart/form-data; boundary=x", None],
)
def test_json_endpoints_need_the_json_content_type(client, participant, db_path, content_type):
    """What a foreign page can send without a CORS preflight (text/plain, forms) is refused: 415."""
    body = json.dumps(
        {"participant": participant["participant"], "pair": participant["pairs"][0], "choice": "left"}
    )
    headers = {} if content_type is None else {"Content-Type": content_type}
    before = count(db_path, "participants")
    assert client.post("/api/answers", data=body, headers=headers).status_code == 415
    assert client.post("/api/participants", data="{}", headers=headers).status_code == 415
    assert client.post("/api/participants", headers=headers).status_code == 415
    assert count(db_path) == 0
    assert count(db_path, "participants") == before


def test_oversized_bodies_are_refused_with_413(make_app, db_path):
    client = make_app(comprehension_check=False, max_content_length=2048).test_client()
    p = client.post("/api/participants", json={}).get_json()
    body = {"participant": p["participant"], "pair": p["pairs"][0], "choice": "left", "pad": "x" * 5000}
    before = count(db_path, "participants")
    r = client.post("/api/answers", data=json.dumps(body), content_type="application/json")
    assert r.status_code == 413
    r = client.post(
        f"/p/{p['participant']}/answer", data={"pair": str(p["pairs"][0]), "choice": "left", "x": "y" * 5000}
    )
    assert r.status_code == 413
    r = client.post(
        "/api/participants", data=json.dumps({"external_id": "z" * 5000}), content_type="application/json"
    )
    assert r.status_code == 413
    assert count(db_path) == 0
    assert count(db_path, "participants") == before


@pytest.mark.parametrize("external_id", [5, ["p1"], {"id": "p1"}, True, "a\x00b", "x" * 101])
def test_bad_external_ids_are_refused_and_no_participant_is_made(client, db_path, external_id):
    before = count(db_path, "participants")
    r = client.post("/api/participants", json={"external_id": external_id})
    assert r.status_code == 400 and "external_id" in r.get_json()["error"]
    assert count(db_path, "participants") == before


def test_external_id_is_stored(client, db_path):
    assert client.post("/api/participants", json={"external_id": "PROLIFIC-42"}).status_code == 201
    assert client.post("/api/participants", json={"external_id": None}).status_code == 201
    assert rows(db_path, "SELECT external_id FROM participants ORDER BY id") == [("PROLIFIC-42",), (None,)]


def test_wrong_methods_and_unknown_routes(client, participant, db_path):
    assert client.get("/api/answers").status_code == 405
    assert client.get("/nope").status_code == 404
    assert client.get(f"/p/{'B' * 24}").status_code == 403
    assert client.get(f"/api/participants/{'B' * 24}").status_code == 403
    assert count(db_path) == 0


def test_form_answers_follow_the_same_rules(client, participant, db_path):
    tok = participant["participant"]
    pair = str(participant["pairs"][0])
    assert client.post(f"/p/{tok}/answer", data={"pair": pair, "choice": "nope"}).status_code == 400
    assert client.post(f"/p/{tok}/answer", data={"pair": "abc", "choice": "left"}).status_code == 400
    # Unicode digits: str.isdigit() accepts "²" but int() does not; "١" (Arabic-Indic one) is not ASCII.
    for digits in ("²", "١", "1²"):
        assert client.post(f"/p/{tok}/answer", data={"pair": digits, "choice": "left"}).status_code == 400
    assert client.post(f"/p/{tok}/answer", data={"pair": "9" * 30, "choice": "left"}).status_code == 400
    assert client.post(f"/p/{tok}/answer", data={"pair": "99999", "choice": "left"}).status_code == 404
    assert client.post(f"/p/{'C' * 24}/answer", data={"pair": pair, "choice": "left"}).status_code == 403
    assert count(db_path) == 0
    r = client.post(f"/p/{tok}/answer", data={"pair": pair, "choice": "cant_tell", "response_ms": "800"})
    assert r.status_code == 303
    assert client.post(f"/p/{tok}/answer", data={"pair": pair, "choice": "left"}).status_code == 409
    # A response time that is not plain ASCII digits is dropped (stored as NULL), never a server error.
    pair2 = str(participant["pairs"][1])
    r = client.post(f"/p/{tok}/answer", data={"pair": pair2, "choice": "same", "response_ms": "³"})
    assert r.status_code == 303
    assert rows(db_path, "SELECT choice, response_ms FROM answers ORDER BY id") == [
        ("cant_tell", 800),
        ("same", None),
    ]


def test_comprehension_check_gates_the_answers(make_app, db_path):
    client = make_app(comprehension_check=True).test_client()
    r = client.post("/start")
    assert r.status_code == 303
    tok = r.headers["Location"].split("/")[2]
    pairs = client.get(f"/api/participants/{tok}").get_json()["pairs"]
    body = {"participant": tok, "pair": pairs[0], "choice": "left"}
    assert client.post("/api/answers", json=body).status_code == 403
    page = client.get(f"/p/{tok}")
    assert b"A short quiz" in page.data
    wrong = {q.key: q.options[-1][0] for q in QUESTIONS}
    r = client.post(f"/p/{tok}/check", data=wrong)
    assert r.status_code == 200 and b"not right yet" in r.data
    assert client.post("/api/answers", json=body).status_code == 403
    assert count(db_path) == 0
    r = client.post(f"/p/{tok}/check", data=correct_check())
    assert r.status_code == 303
    assert rows(db_path, "SELECT check_attempts, check_passed_at IS NOT NULL FROM participants") == [(2, 1)]
    assert client.post("/api/answers", json=body).status_code == 201


def test_researcher_pages_need_the_token(client, participant, db_path):
    answer(client, participant, choice="right")
    for url in ("/summary", "/api/summary", "/export/regret.npz"):
        assert client.get(url).status_code == 403
        assert client.get(url + "?token=wrong-token-0123456789").status_code == 403
        assert client.get(url, headers={"Authorization": "Bearer nope"}).status_code == 403
    r = client.get(f"/api/summary?token={TOKEN}")
    assert r.status_code == 200
    summary = r.get_json()
    assert summary[participant["condition"]]["answers"] == 1
    assert summary[participant["condition"]]["right"] == 1
    assert client.get("/summary", headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 200
    assert client.get(f"/export/bogus.npz?token={TOKEN}").status_code == 404
    r = client.get(f"/export/{participant['condition']}.npz?token={TOKEN}")
    assert r.status_code == 200 and r.data[:2] == b"PK"


def test_security_headers_and_escaping(make_app):
    client = make_app(comprehension_check=False).test_client()
    r = client.get('/?external_id="><script>alert(1)</script>')
    assert b"<script>alert(1)" not in r.data
    assert "script-src 'self'" in r.headers["Content-Security-Policy"]
    assert r.headers["Referrer-Policy"] == "same-origin"  # no Referer (with tokens) to other sites
    assert r.headers["X-Frame-Options"] == "DENY"


def test_html_flow_shows_pairs_then_the_completion_code(make_app, db_path):
    client = make_app(comprehension_check=False, n_pairs=3, conditions="regret").test_client()
    tok = client.post("/start").headers["Location"].split("/")[2]
    assert b"OPPORTUNITY COST" in client.get(f"/p/{tok}/instructions").data
    for k in range(3):
        page = client.get(f"/p/{tok}").data.decode()
        assert f"Pair {k + 1} of 3" in page and "BEST POSSIBLE SCORE GIVEN THESE 3 STEPS" in page
        pair = page.split('name="pair" value="')[1].split('"')[0]
        assert client.post(f"/p/{tok}/answer", data={"pair": pair, "choice": "left"}).status_code == 303
    done = client.get(f"/p/{tok}").data.decode()
    (code,) = rows(db_path, "SELECT completion_code FROM participants")[0]
    assert "Thank you" in done and code in done
    assert count(db_path) == 3


def test_create_app_validates_its_arguments(pool, db_path):
    from elicitation import create_app

    with pytest.raises(ValueError, match="token"):
        create_app(db_path, pool, "regret", "short")
    with pytest.raises(ValueError, match="unknown condition"):
        create_app(db_path, pool, "fancy", TOKEN)
    with pytest.raises(ValueError, match="n_pairs"):
        create_app(db_path, pool, "regret", TOKEN, n_pairs=len(pool) + 1)
