"""``python train.py likelihood`` in-process (thesis Tables 1–2): the README table on the human data,
hand-made conditions, the board option and every bad-data refusal."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

import train
from delivery_env import compile_board, delivery_task
from rlhf.datasets import PreferenceDataset
from rlhf.human import labels_path, pairs_path
from rlhf.labelers import SegmentStatistics, make_synthetic_dataset
from rlhf.likelihood import likelihood_analysis
from rlhf.segments import Segments

HUMAN = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "human"
README_TABLE = {  # data/human/README.md: 10-fold CV, β refit per fold
    "Privileged-Control": (1793, 0.620, 0.573),
    "Pr-Privileged": (2532, 0.506, 0.525),
    "Regret-Privileged": (2531, 0.546, 0.440),
}
MDP = compile_board(delivery_task())


def need_human_data() -> Path:
    if not all(pairs_path(HUMAN, c).is_file() for c in README_TABLE):
        pytest.skip(f"human data not found in {HUMAN.resolve()} (shared/data/human of the workspace)")
    return HUMAN


# ----------------------------------------------------------------------------- the README table


def test_readme_table_through_the_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = need_human_data()
    out = tmp_path / "out"
    assert train.main(["likelihood", "--data", str(folder), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    results = json.loads((out / "results.json").read_text())["conditions"]
    for cond, (n, pr, rg) in README_TABLE.items():
        r = results[cond]
        assert r["n"] == n
        assert r["uninformed"] == pytest.approx(math.log(2))
        assert abs(r["partial_return"] - pr) < 0.01, (cond, r["partial_return"], pr)
        assert abs(r["regret"] - rg) < 0.01, (cond, r["regret"], rg)
        # Ours is the same analysis: agreement to rounding of the published 3 decimals.
        assert abs(r["partial_return"] - pr) <= 0.003 and abs(r["regret"] - rg) <= 0.003
        assert cond in printed
    assert "partial_return" in printed and "regret" in printed


# ----------------------------------------------------------------------------- the command on hand-made data

GOOD_PAIRS = np.array(
    [[[[0, 0], [-1, 0], [0, 1], [0, 1]], [[8, 8], [0, 1], [0, 0], [0, 0]]]] * 6
    + [[[[4, 4], [1, 0], [1, 0], [0, -1]], [[9, 0], [0, 1], [-1, 0], [0, 1]]]] * 6,
    dtype=np.int64,
)
GOOD_Y = np.array([1.0, 0.0, 1.0, 1.0, 0.5, 1.0, 0.0, 0.0, 1.0, 0.0, 0.5, 0.0])


def run_cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = train.main(["likelihood", *args])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_npz_conditions_round_trip_into_the_command(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = tmp_path / "data"
    data.mkdir()
    synth = make_synthetic_dataset(
        MDP, 400, np.random.default_rng(0), noise="stochastic", beta=0.5, gamma=1.0
    )
    named = PreferenceDataset(synth.first, synth.second, synth.labels, {"condition": "Elicited"})
    named.save(data / "export.npz")
    synth.save(data / "unnamed.npz")
    np.save(pairs_path(data, "Human"), GOOD_PAIRS)
    np.save(labels_path(data, "Human"), GOOD_Y)
    rc, _, err = run_cli(
        ["--data", str(data), "--out", str(tmp_path / "o"), "--folds", "4", "--seed", "3"], capsys
    )
    assert rc == 0, err
    res = json.loads((tmp_path / "o" / "results.json").read_text())
    assert set(res["conditions"]) == {"Elicited", "unnamed", "Human"}
    assert res["conditions"]["Elicited"]["n"] == 400 and res["conditions"]["Human"]["n"] == 12
    assert res["settings"]["folds"] == 4 and res["settings"]["seed"] == 3
    direct = likelihood_analysis(
        named, SegmentStatistics.from_mdp(MDP, gamma=1.0), np.random.default_rng(3), folds=4
    )
    assert res["conditions"]["Elicited"]["regret"] == pytest.approx(direct.regret, rel=1e-12)
    assert res["conditions"]["Elicited"]["regret"] < res["conditions"]["Elicited"]["partial_return"]


def test_board_option(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = tmp_path / "data"
    data.mkdir()
    board = tmp_path / "board.json"
    weights = [-1, 10, -50, 1, -1, -2]  # not the task's: the file's weights must be the ones used
    board.write_text(json.dumps({"board": delivery_task().tiles.tolist(), "reward_weights": weights}))
    np.save(pairs_path(data, "Human"), GOOD_PAIRS)
    np.save(labels_path(data, "Human"), GOOD_Y)
    rc, _, err = run_cli(
        ["--data", str(data), "--out", str(tmp_path / "o"), "--board", str(board), "--folds", "3"], capsys
    )
    assert rc == 0, err
    res = json.loads((tmp_path / "o" / "results.json").read_text())
    assert res["settings"]["reward_weights"] == weights
    for bad, message in (("abc", "reward_weights: expected 6 numbers"), ([1, 2], "expected 6 finite")):
        board.write_text(json.dumps({"board": delivery_task().tiles.tolist(), "reward_weights": bad}))
        rc, _, err = run_cli(
            ["--data", str(data), "--out", str(tmp_path / "o3"), "--board", str(board)], capsys
        )
        assert rc == 2 and "board.json" in err and message in err and len(err.strip().splitlines()) == 1
        assert not (tmp_path / "o3").exists()
    missing = tmp_path / "missing.json"
    rc, _, err = run_cli(
        ["--data", str(data), "--out", str(tmp_path / "o2"), "--board", str(missing)], capsys
    )
    assert rc == 2 and "missing.json" in err and len(err.strip().splitlines()) == 1


def _bad(fn):  # type: ignore[no-untyped-def]
    p = GOOD_PAIRS.copy()
    fn(p)
    return p


def _write_npz_bad_state(folder: Path) -> None:
    d = make_synthetic_dataset(MDP, 20, np.random.default_rng(0))
    states = d.first.states.copy()
    states[3, 2] = 100
    PreferenceDataset(Segments(states, d.first.actions), d.second, d.labels, {"condition": "E"}).save(
        folder / "e.npz"
    )


def _write_npz_impossible(folder: Path) -> None:
    d = make_synthetic_dataset(MDP, 20, np.random.default_rng(0))
    states = d.second.states.copy()
    states[5, 1] = 99 if states[5, 0] in (0, 1, 10) else 0  # a jump across the board
    PreferenceDataset(d.first, Segments(states, d.second.actions), d.labels, {"condition": "E"}).save(
        folder / "e.npz"
    )


def _write_npz_truncated(folder: Path) -> None:
    make_synthetic_dataset(MDP, 50, np.random.default_rng(0)).save(folder / "t.npz")
    raw = (folder / "t.npz").read_bytes()
    (folder / "t.npz").write_bytes(raw[: len(raw) // 3])


def _write_npz_pickled(folder: Path) -> None:
    np.savez(folder / "p.npz", format_version=np.array(1), labels=np.array([object()], dtype=object))


def _write_npz_bad_labels(folder: Path) -> None:
    d = make_synthetic_dataset(MDP, 20, np.random.default_rng(0))
    np.savez(
        folder / "l.npz",
        format_version=np.array(1),
        first_states=d.first.states,
        first_actions=d.first.actions,
        second_states=d.second.states,
        second_actions=d.second.actions,
        labels=np.full(20, 1.5),
        metadata=np.array(["{}"]),
    )


def _write_duplicate(folder: Path) -> None:
    np.save(pairs_path(folder, "Human"), GOOD_PAIRS)
    np.save(labels_path(folder, "Human"), GOOD_Y)
    d = make_synthetic_dataset(MDP, 20, np.random.default_rng(0))
    PreferenceDataset(d.first, d.second, d.labels, {"condition": "Human"}).save(folder / "h.npz")


def _human(
    pairs: object = GOOD_PAIRS, y: object = GOOD_Y, raw_pairs: bytes | None = None, raw_y: bytes | None = None
):  # type: ignore[no-untyped-def]
    def write(folder: Path) -> None:
        p, yp = pairs_path(folder, "Human"), labels_path(folder, "Human")
        if raw_pairs is not None:
            p.write_bytes(raw_pairs)
        elif pairs is not None:
            np.save(p, pairs, allow_pickle=True)
        if raw_y is not None:
            yp.write_bytes(raw_y)
        elif y is not None:
            np.save(yp, y, allow_pickle=True)

    return write


def _truncated_npy() -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, GOOD_PAIRS)
    return buf.getvalue()[:-30]


CLI_BAD_CASES = [
    ("wrong shape", _human(pairs=GOOD_PAIRS[:, 0]), "segment_pairs.npy", r"expected shape \(N, 2, L\+1, 2\)"),
    ("labels NaN", _human(y=np.where(np.arange(12) == 4, np.nan, GOOD_Y)), "_Y.npy", "row 4 is nan"),
    ("labels > 1", _human(y=GOOD_Y * 2), "_Y.npy", r"labels must be finite probabilities in \[0, 1\]"),
    ("labels < 0", _human(y=GOOD_Y - 1), "_Y.npy", r"in \[0, 1\]; row 1 is -1\.0"),
    (
        "off board",
        _human(pairs=_bad(lambda p: p.__setitem__((7, 1, 0), [9, 10]))),
        "segment_pairs.npy",
        r"start cell \(9, 10\) of pair 7 \(segment 1\) is off the 10x10 board",
    ),
    (
        "terminal start",
        _human(pairs=_bad(lambda p: p.__setitem__((2, 0, 0), [2, 2]))),
        "segment_pairs.npy",
        r"start cell \(2, 2\) of pair 2 \(segment 0\) is a terminal or house cell",
    ),
    (
        "bad move",
        _human(pairs=_bad(lambda p: p.__setitem__((0, 0, 1), [2, 0]))),
        "segment_pairs.npy",
        r"move 1 of pair 0 \(segment 0\) is \(2, 0\), not one of",
    ),
    (
        "early padding",
        _human(pairs=_bad(lambda p: p.__setitem__((9, 1, 1), [0, 0]))),
        "segment_pairs.npy",
        r"\(0, 0\) padding but the segment has not entered a terminal",
    ),
    ("length mismatch", _human(y=GOOD_Y[:10]), "_Y.npy", "has 10 labels but .* has 12 pairs"),
    ("empty file", _human(raw_y=b""), "_Y.npy", "empty file"),
    (
        "no rows",
        _human(pairs=GOOD_PAIRS[:0], y=GOOD_Y[:0]),
        "segment_pairs.npy",
        "contains no preference pairs",
    ),
    ("pickled", _human(y=np.array([None] * 12, dtype=object)), "_Y.npy", "contains pickled objects"),
    (
        "truncated",
        _human(raw_pairs=_truncated_npy()),
        "segment_pairs.npy",
        r"truncated \.npy data \(the header declares",
    ),
    ("missing Y", _human(y=None), "segment_pairs.npy", "has no matching segment_pairs/Y partner file"),
    (
        "fewer than folds",
        _human(pairs=GOOD_PAIRS[:5], y=GOOD_Y[:5]),
        "segment_pairs.npy",
        "has 5 pairs, fewer than --folds 10",
    ),
    ("npz bad state", _write_npz_bad_state, "e.npz", "state index 100 out of range"),
    (
        "npz impossible",
        _write_npz_impossible,
        "e.npz",
        "pair 5, second segment, step 0: transition .* is impossible",
    ),
    ("npz truncated", _write_npz_truncated, "t.npz", "corrupt or truncated"),
    ("npz pickled", _write_npz_pickled, "p.npz", "contains pickled objects"),
    ("npz labels", _write_npz_bad_labels, "l.npz", r"labels must be finite probabilities in \[0, 1\]"),
    ("duplicate condition", _write_duplicate, "h.npz", "condition 'Human' is also in"),
    (
        "no data",
        lambda folder: (folder / "notes.txt").write_text("nothing here"),
        "data",
        "no preference data",
    ),
]


@pytest.mark.parametrize(
    ("name", "make", "where", "message"), CLI_BAD_CASES, ids=[c[0] for c in CLI_BAD_CASES]
)
def test_command_refuses_bad_data(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    name: str,
    make,
    where: str,
    message: str,  # type: ignore[no-untyped-def]
) -> None:
    data = tmp_path / "data"
    data.mkdir()
    make(data)
    out = tmp_path / "out"
    rc, stdout, err = run_cli(["--data", str(data), "--out", str(out)], capsys)
    assert rc == 2, (name, stdout, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("error: ")
    assert where in lines[0]
    assert re.search(message, lines[0]), lines[0]
    assert not (out / "results.json").exists()


def test_command_refuses_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = run_cli(["--data", str(tmp_path / "nope"), "--out", str(tmp_path / "o")], capsys)
    assert rc == 2 and "nope: not a directory" in err and len(err.strip().splitlines()) == 1
    rc, _, err = run_cli(["--data", str(tmp_path), "--out", str(tmp_path / "o"), "--folds", "1"], capsys)
    assert rc == 2 and "--folds must be at least 2" in err
