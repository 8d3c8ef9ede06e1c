"""A human teacher for the online loop: the loop posts each round's queries to a study database, the
real WSGI app serves them to a participant (a thread answering through the app, as a person would by
the shown segments' money), and the loop learns from the answers. Resume after a kill without asking
again, proceeding without answers after a timeout, and forged or stale input refused."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from elicit_helpers import TOKEN, correct_check, rows

import train
from delivery_env import compile_board, delivery_task
from elicitation import condition_dataset, create_app
from elicitation.queue import QueuePairs, StudyQueue
from rlhf.experiments.online import OnlineSettings, run_online
from rlhf.io import read_json, read_npz
from rlhf.rollouts import RolloutPreferences, RolloutSegments, collect_pairs
from rlhf.teachers import PartialReturnTeacher, QueueTeacher

ENV = "delivery_env/Delivery-v0"
REPO = Path(__file__).resolve().parents[2]
MDP = compile_board(delivery_task())


class Killed(BaseException):
    """The loop process dies (not an error the code could handle)."""


def settings(teacher: str, queries: int = 8, n_rounds: int = 2) -> OnlineSettings:
    return OnlineSettings(
        ENV,
        queries=queries,
        seeds=(0,),
        methods=("uniform_partial_return",),
        teacher=teacher,  # type: ignore[arg-type]
        n_rounds=n_rounds,
        n_members=1,
        oversampling=2,
        first_round_steps=30,
        steps_per_round={"partial_return": 20, "regret": 20, "greedy_advantage": 20},
    )


def money(side: dict[str, Any]) -> float:
    """What the participant sees a drive earn: its partial return on the board."""
    s, a = np.array(side["states"]), np.array(side["actions"])
    return float(MDP.features(s[:-1], a, s[1:]).sum(axis=0) @ MDP.reward_weights)


class Person(threading.Thread):
    """A participant answering through the app's JSON API: left / right / same by the money shown.

    ``budget``: answers to give before pausing (``None``: no limit); on pausing they open the next
    pair without answering it. Stops at ``stop``.
    """

    def __init__(self, app: Any, budget: int | None = None) -> None:
        super().__init__(daemon=True)
        self.client = app.test_client()
        self.token = self.client.post("/api/participants", json={}).get_json()["participant"]
        self.budget = budget
        self.given = 0
        self.shown: list[int] = []
        self.stop = threading.Event()
        self.failure: str | None = None
        self.peeked: int | None = None

    def run(self) -> None:
        while not self.stop.is_set():
            paused = self.budget is not None and self.given >= self.budget
            if paused and self.peeked is not None:
                time.sleep(0.01)
                continue
            r = self.client.get(f"/api/participants/{self.token}/next").get_json()
            if r["status"] != "pair":
                time.sleep(0.01)
                continue
            if paused:
                self.peeked = r["pair"]
                continue
            self.peeked = None
            self.shown.append(r["pair"])
            left, right = money(r["left"]), money(r["right"])
            choice = "same" if abs(left - right) < 1e-9 else ("left" if left > right else "right")
            a = self.client.post(
                "/api/answers", json={"participant": self.token, "pair": r["pair"], "choice": choice}
            )
            if a.status_code != 201:
                self.failure = f"{a.status_code} {a.get_json()}"
                return
            self.given += 1


def study(db: Path, **kw: Any) -> Any:
    kw.setdefault("comprehension_check", False)
    kw.setdefault("n_pairs", 100)
    return create_app(db, QueuePairs.for_database(db), ("sum-of-rewards",), TOKEN, **kw)


def loop_dir(out: Path) -> Path:
    return out / "loops" / "uniform_partial_return" / "seed_0"


def test_the_loop_learns_from_a_participant_answering_through_the_app_and_resumes_after_a_kill(
    tmp_path: Path,
) -> None:
    db, out = tmp_path / "study.sqlite", tmp_path / "human"
    queue = StudyQueue(db)  # the loop's side creates the database; the app then opens it
    person = Person(study(db), budget=2 + 3)  # round 0 (2 queries) and 3 of round 1's 6
    person.start()

    def sleep_then_die(seconds: float) -> None:
        if person.given >= person.budget:  # type: ignore[operator]
            raise Killed
        time.sleep(seconds)

    killed = QueueTeacher(queue, poll_s=0.01, sleep=sleep_then_die)
    with pytest.raises(Killed):
        run_online(settings("human"), out, teacher=killed)
    # killed while waiting in round 1: round 0's labels are on disk, round 1's batch is still open
    assert (loop_dir(out) / "labels" / "round_0000.npz").is_file()
    assert not (loop_dir(out) / "labels" / "round_0001.npz").exists()
    assert rows(db, "SELECT COUNT(*) FROM queue_batches WHERE closed_at IS NULL") == [(1,)]

    person.budget = None  # the participant goes on while the loop restarts
    results = run_online(settings("human"), out, teacher=QueueTeacher(StudyQueue(db), poll_s=0.01))
    person.stop.set()
    person.join(10)
    assert person.failure is None

    # every pair the loop posted was shown and answered exactly once: none asked again after the kill
    assert rows(db, "SELECT COUNT(*) FROM queue_batches") == [(2,)]
    assert rows(db, "SELECT COUNT(*), COUNT(DISTINCT pair_id) FROM answers") == [(8, 8)]
    assert sorted(person.shown) == list(range(8))
    assert rows(db, "SELECT COUNT(*) FROM queue_batches WHERE closed_at IS NULL") == [(0,)]

    # the labels are the participant's answers in the loop's orientation (left/right swaps undone):
    # exactly what the noiseless partial-return teacher gives for the same pairs
    prefs = RolloutPreferences.load(loop_dir(out) / "preferences.npz")
    np.testing.assert_array_equal(prefs.labels, PartialReturnTeacher()(prefs.first, prefs.second))
    assert rows(db, "SELECT COUNT(DISTINCT swapped) FROM answers") == [(2,)]  # both orientations shown

    # ... so the loop ends exactly where the synthetic teacher's loop ends
    synthetic = run_online(settings("partial_return"), tmp_path / "synthetic")
    assert results["methods"] == synthetic["methods"]


def test_the_loop_proceeds_without_answers_after_the_timeout_and_late_answers_are_refused(
    tmp_path: Path,
) -> None:
    db, out = tmp_path / "study.sqlite", tmp_path / "human"
    app = study(db)
    person = Person(app, budget=3)  # round 0's 2 and 1 of round 1's 6, then one pair left open
    person.start()
    teacher = QueueTeacher(StudyQueue(db), timeout_s=5.0, poll_s=0.01)
    run_online(settings("human"), out, teacher=teacher)
    person.stop.set()
    person.join(10)
    assert person.failure is None and person.given == 3 and person.peeked is not None

    rounds = read_json(loop_dir(out) / "result.json")["result"]["rounds"]
    assert [r["queries_used"] for r in rounds] == [2, 8]  # asked: all of them
    assert [r["n_labelled"] for r in rounds] == [2, 3]  # labelled: the three answers
    assert not np.isnan(read_npz(loop_dir(out) / "labels" / "round_0000.npz")["labels"]).any()
    labels = read_npz(loop_dir(out) / "labels" / "round_0001.npz")["labels"]
    assert np.isnan(labels).sum() == 5 and not np.isnan(labels[person.shown[2] - 2])

    # the participant had the next pair open when its batch was closed: answering it now is refused,
    # nothing is stored, and their page has nothing to show until the loop posts again
    client = person.client
    open_pair = rows(
        db,
        "SELECT a.pair_id FROM assignments a LEFT JOIN answers x ON x.participant_id = a.participant_id "
        "AND x.pair_id = a.pair_id WHERE x.id IS NULL",
    )
    assert open_pair == [(person.peeked,)]
    r = client.post(
        "/api/answers", json={"participant": person.token, "pair": open_pair[0][0], "choice": "left"}
    )
    assert r.status_code == 410 and "no longer asked" in r.get_json()["error"]
    assert rows(db, "SELECT COUNT(*) FROM answers") == [(3,)]
    assert client.get(f"/api/participants/{person.token}/next").get_json()["status"] == "waiting"
    page = client.get(f"/p/{person.token}").get_data(as_text=True)
    assert "Preparing the next drives" in page and 'http-equiv="refresh"' in page
    assert rows(db, "SELECT COUNT(*) FROM assignments") == [(3,)]  # the withdrawn one is gone


def pairs(n: int, seed: int = 0) -> tuple[RolloutSegments, RolloutSegments]:
    import gymnasium as gym

    return collect_pairs(gym.make(ENV), None, n, np.random.default_rng(seed), length=3)


def test_only_pairs_the_loop_posted_to_this_participant_can_be_answered(tmp_path: Path) -> None:
    db = tmp_path / "study.sqlite"
    queue = StudyQueue(db)
    client = study(db, n_pairs=3).test_client()
    first, second = pairs(4)
    queue.post("ab" * 16, first, second)
    alice = client.post("/api/participants", json={}).get_json()["participant"]
    bob = client.post("/api/participants", json={}).get_json()["participant"]
    shown = client.get(f"/api/participants/{alice}/next").get_json()
    other = client.get(f"/api/participants/{bob}/next").get_json()
    assert shown["status"] == other["status"] == "pair" and shown["pair"] != other["pair"]  # spread out

    def answer(who: str, pair: Any, choice: str = "left") -> Any:
        return client.post("/api/answers", json={"participant": who, "pair": pair, "choice": choice})

    assert answer(alice, other["pair"]).status_code == 404  # Bob's pair, not Alice's
    assert answer(alice, 99).status_code == 404  # no such pair
    assert answer(alice, 2**40).status_code == 404
    assert answer("forged-participant-id-000", shown["pair"]).status_code == 403
    assert answer(alice, "1").status_code == 400
    assert answer(alice, shown["pair"], "maybe").status_code == 400
    assert answer(alice, shown["pair"]).status_code == 201
    assert answer(alice, shown["pair"], "right").status_code == 409  # one answer per participant-pair
    assert rows(db, "SELECT COUNT(*) FROM answers") == [(1,)]
    # at most n_pairs answers each, then the end page
    for _ in range(2):
        nxt = client.get(f"/api/participants/{alice}/next").get_json()
        assert answer(alice, nxt["pair"], "same").status_code == 201
    assert client.get(f"/api/participants/{alice}/next").get_json()["status"] == "done"
    state = queue.answers("ab" * 16)
    assert state.answered.sum() == 3 and not state.closed


def test_posting_is_checked_and_idempotent(tmp_path: Path) -> None:
    db = tmp_path / "study.sqlite"
    queue = StudyQueue(db)
    first, second = pairs(3)
    queue.post("cd" * 16, first, second)
    queue.post("cd" * 16, first, second)  # a restarted loop posting its round again: nothing new
    assert rows(db, "SELECT COUNT(*) FROM pairs") == [(3,)]
    with pytest.raises(ValueError, match="already posted with other pairs"):
        queue.post("cd" * 16, second, first)
    with pytest.raises(ValueError, match="batch id"):
        queue.post("../../etc", first, second)
    with pytest.raises(KeyError, match="no batch"):
        queue.answers("ef" * 16)
    bad = np.array(first.states)
    bad[0, 2] = (bad[0, 1] + 37) % MDP.n_states  # a jump no move can make
    jumped = RolloutSegments(
        first.observations, first.actions, first.rewards, first.terminated, first.absorbing, 4, bad
    )
    with pytest.raises(ValueError, match=r"first segment of pair 0: step 1 .* cannot reach"):
        queue.post("ef" * 16, jumped, second)
    stateless = RolloutSegments(
        first.observations, first.actions, first.rewards, first.terminated, first.absorbing, 4
    )
    with pytest.raises(ValueError, match="no tabular states"):
        queue.post("ef" * 16, stateless, second)
    with pytest.raises(ValueError, match="3-step segments"):
        StudyQueue(db, segment_length=4)
    assert rows(db, "SELECT COUNT(*) FROM pairs") == [(3,)]


def test_a_pool_study_and_a_queue_study_are_not_confused(tmp_path: Path, make_app, db_path) -> None:
    make_app()
    with pytest.raises(ValueError, match="fixed pool"):
        StudyQueue(db_path)
    queue_db = tmp_path / "queue.sqlite"
    StudyQueue(queue_db)
    from elicitation import PairPool

    with pytest.raises(ValueError, match="add --queue"):
        create_app(queue_db, PairPool.sample(10, np.random.default_rng(0)), "regret", TOKEN, n_pairs=2)


def test_pages_serve_queue_pairs_one_at_a_time(tmp_path: Path) -> None:
    db = tmp_path / "study.sqlite"
    queue = StudyQueue(db)
    client = study(db, comprehension_check=True).test_client()
    r = client.post("/start", data={})
    token = r.headers["Location"].rstrip("/").split("/")[-2]
    assert 'name="choice"' not in client.get(f"/p/{token}").get_data(as_text=True)  # the check first
    client.post(f"/p/{token}/check", data=correct_check())
    assert "Preparing the next drives" in client.get(f"/p/{token}").get_data(as_text=True)
    first, second = pairs(2)
    queue.post("12" * 16, first, second)
    page = client.get(f"/p/{token}").get_data(as_text=True)
    assert "Which drive do you prefer?" in page and "Pair 1 of 100" in page and "SCORE" in page
    assert client.post(f"/p/{token}/answer", data={"pair": "0", "choice": "left"}).status_code == 303
    assert "Pair 2 of 100" in client.get(f"/p/{token}").get_data(as_text=True)
    assert queue.answers("12" * 16).answered.tolist() == [True, False]
    summary = client.get(f"/summary?token={TOKEN}").get_data(as_text=True)
    assert "2 posted in\n  1 rounds (1 open), 1\n  answered" in summary
    api = client.get("/api/summary", headers={"Authorization": f"Bearer {TOKEN}"}).get_json()
    assert api["queue"] == {"batches_open": 1, "batches_closed": 0, "pairs": 2, "pairs_answered": 1}
    (shown,) = rows(db, "SELECT swapped FROM assignments WHERE pair_id = 0")
    ds = condition_dataset(db, "sum-of-rewards")  # the export is the same as for a pool study
    left = second if shown[0] else first
    np.testing.assert_array_equal(ds.first.states, left.states[:1])
    assert ds.labels.tolist() == [1.0]


def test_commands_refuse_a_human_teacher_without_a_queue_and_serve_one(tmp_path: Path, capsys) -> None:
    assert train.main(["online", "--teacher", "human", "--out", str(tmp_path / "o")]) == 2
    assert "--queue" in capsys.readouterr().err
    assert train.main(["online", "--queue", str(tmp_path / "q.sqlite"), "--out", str(tmp_path / "o")]) == 2
    assert "only with --teacher human" in capsys.readouterr().err
    argv = [
        "online",
        "--teacher",
        "human",
        "--queue",
        str(tmp_path / "q.sqlite"),
        "--out",
        str(tmp_path / "o"),
    ]
    assert train.main([*argv, "--proceed-at", "0"]) == 2
    assert "--proceed-at" in capsys.readouterr().err
    db = tmp_path / "q.sqlite"
    assert train.main(["elicit", "--db", str(db), "--queue", "--dry-run", "--token", "t" * 20]) == 0
    out = capsys.readouterr().out
    assert "pairs from the online loop's queue" in out
    StudyQueue(db)  # the loop side opens what the app created
    assert train.main(["elicit", "--db", str(db), "--dry-run", "--token", "t" * 20]) == 2
    assert "add --queue" in capsys.readouterr().err


class Reply:
    def __init__(self, status: int, body: bytes) -> None:
        self.status_code, self._body = status, body

    def get_json(self) -> Any:
        return json.loads(self._body)


class HttpClient:
    """The few calls ``Person`` makes, over HTTP to a real server (``base`` may change: a restart)."""

    def __init__(self, base: str) -> None:
        self.base = base

    def _call(self, method: str, path: str, body: Any = None) -> Reply:
        data = None if body is None else json.dumps(body).encode()
        headers = {} if body is None else {"Content-Type": "application/json"}
        while True:
            req = urllib.request.Request(self.base + path, data, headers, method=method)
            try:
                with urllib.request.urlopen(req, timeout=60) as r:
                    return Reply(r.status, r.read())
            except urllib.error.HTTPError as e:
                return Reply(e.code, e.read())
            except (urllib.error.URLError, ConnectionError):
                time.sleep(0.05)  # the server is down (killed): try again, as a browser's reload would

    def get(self, path: str) -> Reply:
        return self._call("GET", path)

    def post(self, path: str, json: Any = None) -> Reply:
        return self._call("POST", path, json)


def start_server(db: Path) -> tuple[subprocess.Popen[str], str]:
    cmd = [sys.executable, str(REPO / "train.py"), "elicit", "--db", str(db), "--queue", "--port", "0",
           "--no-comprehension-check", "--condition", "sum-of-rewards", "--token", "k" * 20, "--no-access-log"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=REPO)
    assert proc.stdout is not None
    for line in proc.stdout:
        m = re.match(r"participant link: (http://localhost:\d+)/", line)
        if m:
            return proc, m.group(1)
    raise AssertionError(f"the server did not start (exit {proc.wait()})")


def loop_command(db: Path, out: Path, teacher: str = "human") -> list[str]:
    cmd = [sys.executable, str(REPO / "train.py"), "online", "--teacher", teacher, "--out", str(out),
           "--queries", "8", "--n-rounds", "2", "--methods", "uniform_partial_return", "--n-members", "1", "--seeds", "1"]  # fmt: skip
    return cmd + (["--queue", str(db), "--poll-seconds", "0.05"] if teacher == "human" else [])


def wait_for(condition: Any, what: str, timeout_s: float = 240.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


@pytest.mark.slow
def test_the_two_commands_survive_kill_9_of_the_loop_and_of_the_server(tmp_path: Path) -> None:
    """`train.py online --teacher human` and `train.py elicit --queue` as real processes; both are
    killed with SIGKILL in the middle of round 1 and started again; nothing is lost or asked twice."""
    db, out = tmp_path / "study.sqlite", tmp_path / "human"
    server, base = start_server(db)
    loop = subprocess.Popen(
        loop_command(db, out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=REPO
    )
    procs = [server, loop]
    try:
        client = HttpClient(base)
        person = Person(SimpleNamespace(test_client=lambda: client), budget=2 + 2)
        person.start()
        wait_for(lambda: person.peeked is not None and (loop_dir(out) / "labels" / "round_0000.npz").is_file(),
                 "round 0 answered and 2 of round 1")  # fmt: skip
        loop.send_signal(signal.SIGKILL)
        server.send_signal(signal.SIGKILL)
        loop.wait(30)
        server.wait(30)
        assert rows(db, "SELECT COUNT(*) FROM answers") == [(4,)]  # every acknowledged answer is there
        server, client.base = start_server(db)
        person.budget = None
        loop = subprocess.Popen(
            loop_command(db, out), stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=REPO
        )
        procs = [server, loop]
        _, stderr = loop.communicate(timeout=300)
        assert loop.returncode == 0, stderr[-2000:]
        person.stop.set()
        person.join(30)
        assert person.failure is None
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(30)
    assert rows(db, "SELECT COUNT(*), COUNT(DISTINCT pair_id) FROM answers") == [(8, 8)]
    assert sorted(person.shown) == list(range(8))
    assert rows(db, "SELECT COUNT(*) FROM queue_batches WHERE closed_at IS NOT NULL") == [(2,)]
    synthetic = tmp_path / "synthetic"
    assert (
        subprocess.run(
            loop_command(db, synthetic, "partial_return"), cwd=REPO, capture_output=True
        ).returncode
        == 0
    )
    assert read_json(out / "results.json")["methods"] == read_json(synthetic / "results.json")["methods"]
