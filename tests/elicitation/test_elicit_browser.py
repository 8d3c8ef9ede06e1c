"""A real browser (Debian's headless Chromium driven by Playwright) goes through the instructions,
the comprehension check and several pairs in each condition; the answers appear in the database and
in the export. Set UPDATE_SCREENSHOTS=1 to refresh docs/img/elicitation_<condition>.png."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from elicit_helpers import TOKEN, rows

from elicitation import CONDITIONS, PairPool, ServerThread, condition_dataset, create_app
from elicitation.check import QUESTIONS

CHROMIUM = Path("/usr/bin/chromium")
ARGS = [
    "--no-sandbox",
    "--headless",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
DOCS_IMG = Path(__file__).resolve().parents[2] / "docs" / "img"
CHOICE_SEQUENCE = ["left", "right", "same", "cant_tell", "left"]
PROLIFIC = "https://app.prolific.com/submissions/complete?cc={completion_code}"

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def browser():
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is absent (install Debian's chromium: apt-get install -y chromium)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    with sync_api.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=str(CHROMIUM), args=ARGS, timeout=30_000)
        yield b
        b.close()


@pytest.fixture(scope="module")
def docs_pool() -> PairPool:
    """Five telling pairs for the screenshots: no bumps, and one segment ends the delivery or picks
    up a coin."""
    big = PairPool.sample(3000, np.random.default_rng(2))
    terminal = big.mdp.terminal_mask

    def moves(seg):
        s = seg.states
        return (s[:, 1:] != s[:, :-1]) | terminal[s[:, :-1]]

    def telling(seg):
        coin = np.isin(big.board.tiles.ravel()[seg.states[:, 1:]], [4, 10]).any(axis=1)
        return terminal[seg.end_states] | coin

    keep = moves(big.first).all(1) & moves(big.second).all(1) & (telling(big.first) | telling(big.second))
    idx = np.flatnonzero(keep)[: len(CHOICE_SEQUENCE)]
    return PairPool(big.board, big.first[idx], big.second[idx])


def _instructions(page, condition: str, tmp_path: Path) -> None:
    """The money rules, and this condition's numbers only."""
    text = page.inner_text("main")
    for rule in ("$1 of gas", "costs $2", "+$50", "−$50", "the delivery ends"):
        assert rule in text
    assert ("OPPORTUNITY COST" in text) == (condition == "regret")
    assert ("SCORE" in text) == (condition != "no-stats")
    if condition == "regret":
        page.screenshot(path=str(tmp_path / "elicitation_instructions.png"), full_page=True)
    page.click("#continue")


def _comprehension_check(page) -> None:
    """A wrong attempt is refused, then a correct one passes."""
    page.check(f"input[name='{QUESTIONS[0].key}'][value='50']")
    for q in QUESTIONS[1:]:
        page.check(f"input[name='{q.key}'][value='{q.correct}']")
    page.click("#submit-check")
    assert "not right yet" in page.inner_text("main")
    assert page.locator("fieldset.wrong").count() == 1
    for q in QUESTIONS:
        page.check(f"input[name='{q.key}'][value='{q.correct}']")
    page.click("#submit-check")


#: What each segment's statistics box must say, per condition (no box at all without statistics).
STATS_SHOWN = {
    "no-stats": (),
    "sum-of-rewards": ("SCORE", "$"),
    "regret": ("BEST POSSIBLE SCORE FROM START", "OPPORTUNITY COST"),
}


def _answer_pairs(page, condition: str, shot: Path) -> None:
    """Every pair shows two boards with their segments and this condition's statistics; answered in turn."""
    for k, choice in enumerate(CHOICE_SEQUENCE):
        assert f"Pair {k + 1} of {len(CHOICE_SEQUENCE)}" in page.inner_text("header")
        assert page.locator("svg.board").count() == 2
        assert page.locator("svg.board g.segment").count() == 2
        stats = page.locator("dl.stats").all_inner_texts()
        words = STATS_SHOWN[condition]
        assert len(stats) == (2 if words else 0), stats
        assert all(w in s for s in stats for w in words), stats
        if k == 0:
            page.screenshot(path=str(shot), full_page=True)
        page.click(f"#choice-{choice}")


def _end_page(page, redirect: bool, completed: list[str]) -> str:
    """The thank-you page and its completion code; with a platform URL, the redirect to it."""
    assert "Thank you" in page.inner_text("main")
    code = page.inner_text("#completion-code")
    if redirect:  # the end page sends the participant back to the platform by itself
        assert code == "C0DE1234"
        assert page.get_attribute("#completion-link", "href") == PROLIFIC.format(completion_code=code)
        page.wait_for_url("https://app.prolific.com/**", timeout=15_000)
        assert completed == [PROLIFIC.format(completion_code=code)]
    else:
        assert page.locator("#completion-link").count() == 0
    return code


def _check_stored(db: Path, condition: str, code: str) -> None:
    """The answers in the database (timed by the page's script) and in the export."""
    stored = rows(
        db,
        "SELECT x.condition, x.choice, x.response_ms, p.external_id, p.completion_code, "
        "p.check_attempts FROM answers x JOIN participants p ON p.id = x.participant_id ORDER BY x.id",
    )
    assert [r[1] for r in stored] == CHOICE_SEQUENCE
    assert {r[0] for r in stored} == {condition}
    assert all(r[2] is not None and r[2] >= 0 for r in stored)  # the page's script timed each answer
    assert {(r[3], r[4], r[5]) for r in stored} == {("browser-test", code, 2)}
    ds = condition_dataset(db, condition)
    assert ds.labels.tolist() == [1.0, 0.0, 0.5, 1.0]  # "can't tell" left out
    assert ds.metadata["excluded_cant_tell"] == 1


def _update_screenshots(tmp_path: Path, shot: Path) -> None:
    DOCS_IMG.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(shot, DOCS_IMG / shot.name)
    if (tmp_path / "elicitation_instructions.png").exists():
        shutil.copyfile(tmp_path / "elicitation_instructions.png", DOCS_IMG / "elicitation_instructions.png")


@pytest.mark.parametrize("condition", CONDITIONS)
def test_a_participant_goes_through_the_study_in_a_browser(browser, docs_pool, condition, tmp_path):
    db = tmp_path / "study.sqlite"
    # One condition ends with the Prolific redirect (answered by Playwright, nothing leaves the machine).
    redirect = condition == "regret"
    app = create_app(
        db,
        docs_pool,
        condition,
        TOKEN,
        n_pairs=len(CHOICE_SEQUENCE),
        seed=4,
        completion_code="C0DE1234" if redirect else None,
        completion_url=PROLIFIC if redirect else None,
    )
    page = browser.new_page(viewport={"width": 1280, "height": 900})
    page.set_default_timeout(10_000)
    console_errors: list[str] = []
    page.on("console", lambda m: console_errors.append(m.text) if m.type == "error" else None)
    completed: list[str] = []

    def prolific(route):
        completed.append(route.request.url)
        route.fulfill(status=200, content_type="text/html", body="<p id='prolific'>submission complete</p>")

    page.route("https://app.prolific.com/**", prolific)
    shot = tmp_path / f"elicitation_{condition}.png"
    try:
        with ServerThread(app) as server:
            page.goto(server.url + "/?PROLIFIC_PID=browser-test")
            page.click("#start")
            _instructions(page, condition, tmp_path)
            _comprehension_check(page)
            _answer_pairs(page, condition, shot)
            code = _end_page(page, redirect, completed)
    finally:
        page.close()
    assert not console_errors, console_errors  # e.g. a CSP violation
    _check_stored(db, condition, code)
    assert shot.stat().st_size > 10_000
    if os.environ.get("UPDATE_SCREENSHOTS") == "1":
        _update_screenshots(tmp_path, shot)


def test_a_participant_answers_an_online_loops_queries_in_a_browser(browser, tmp_path):
    """A queue study: the pairs the loop posted, one page each; then the waiting page, which reloads
    itself (under the strict CSP) and shows the next round's pair as soon as the loop posts it."""
    import gymnasium as gym

    from elicitation.queue import QueuePairs, StudyQueue
    from rlhf.rollouts import collect_pairs

    db = tmp_path / "study.sqlite"
    queue = StudyQueue(db)
    app = create_app(db, QueuePairs.for_database(db), "regret", TOKEN, n_pairs=10, comprehension_check=False)
    first, second = collect_pairs(gym.make("delivery_env/Delivery-v0"), None, 3, np.random.default_rng(3))
    queue.post("aa" * 16, first[:2], second[:2])
    page = browser.new_page(viewport={"width": 1280, "height": 900})
    page.set_default_timeout(10_000)
    console_errors: list[str] = []
    page.on("console", lambda m: console_errors.append(m.text) if m.type == "error" else None)
    try:
        with ServerThread(app) as server:
            page.goto(server.url + "/")
            page.click("#start")
            page.click("#continue")
            for k, choice in enumerate(["left", "right"]):
                assert f"Pair {k + 1} of 10" in page.inner_text("header")
                assert page.locator("svg.board g.segment").count() == 2
                assert "OPPORTUNITY COST" in page.inner_text("main")
                page.click(f"#choice-{choice}")
            page.wait_for_selector("#waiting")
            queue.close("aa" * 16)  # the loop goes on and posts its next round
            queue.post("bb" * 16, first[2:], second[2:])
            page.wait_for_selector("#choice-same", timeout=20_000)  # the page reloaded by itself
            assert "Pair 3 of 10" in page.inner_text("header")
            page.click("#choice-same")
            page.wait_for_selector("#waiting")
    finally:
        page.close()
    assert not console_errors, console_errors
    assert queue.answers("aa" * 16).answered.tolist() == [True, True]
    assert queue.answers("bb" * 16).labels.tolist() == [0.5]
    assert [r[0] for r in rows(db, "SELECT choice FROM answers ORDER BY id")] == ["left", "right", "same"]
