"""The delivery-grid importer of the published human-preference format (delivery_env.human): exact agreement with the published X files,
label direction, padding, and every refusal of bad data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from delivery_env import Board, compile_board, delivery_task
from delivery_env.human import load_human_condition, load_human_data, segments_from_moves
from rlhf.human import find_human_conditions, labels_path, pairs_path, unpaired_human_files
from rlhf.labelers import SegmentStatistics

HUMAN = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "human"
CONDITIONS = {"Privileged-Control": 1793, "Pr-Privileged": 2532, "Regret-Privileged": 2531}

MDP = compile_board(delivery_task())
SHAPE = MDP.shape


def need_human_data() -> Path:
    if not all(pairs_path(HUMAN, c).is_file() for c in CONDITIONS):
        pytest.skip(f"human data not found in {HUMAN.resolve()} (shared/data/human of the workspace)")
    return HUMAN


# ----------------------------------------------------------------------------- the published data


def test_find_conditions() -> None:
    folder = need_human_data()
    assert set(CONDITIONS) <= set(find_human_conditions(folder))
    assert unpaired_human_files(folder) == []


@pytest.mark.parametrize("condition", sorted(CONDITIONS))
def test_recomputed_statistics_equal_x_files_exactly(condition: str) -> None:
    """Δ partial return, ΔV*(start), ΔV*(end), second − first at γ = 1, equal X bit for bit. (Only the
    test reads X; the importer never does.)"""
    folder = need_human_data()
    d = load_human_condition(folder, condition, MDP)
    assert len(d) == CONDITIONS[condition]
    assert d.metadata == {
        "condition": condition,
        "source": f"{condition}_full_filtered_segment_pairs.npy",
        "format": "human",
    }
    stats = SegmentStatistics.from_mdp(MDP, gamma=1.0)
    x = np.load(folder / f"{condition}_full_filtered_X.npy", allow_pickle=False)
    got = np.stack(
        [
            stats.partial_return(d.second) - stats.partial_return(d.first),
            stats.start_values(d.second) - stats.start_values(d.first),
            stats.end_values(d.second) - stats.end_values(d.first),
        ],
        axis=1,
    )
    np.testing.assert_array_equal(got, x)
    # Regret = Σ −A* agrees with the deterministic form used by the X files' analysis (X0 + X2 − X1).
    np.testing.assert_array_equal(stats.regret(d.first) - stats.regret(d.second), x[:, 0] + x[:, 2] - x[:, 1])
    y = np.load(labels_path(folder, condition), allow_pickle=False)
    np.testing.assert_array_equal(d.labels, 1.0 - y)


def test_label_direction_against_partial_return() -> None:
    """Pairs whose first segment has a much higher partial return are mostly labelled first-preferred."""
    folder = need_human_data()
    d = load_human_condition(folder, "Pr-Privileged", MDP)
    stats = SegmentStatistics.from_mdp(MDP, gamma=1.0)
    delta = stats.partial_return(d.first) - stats.partial_return(d.second)
    assert d.labels[delta > 40].mean() > 0.8
    assert d.labels[delta < -40].mean() < 0.2


def test_padding_only_after_termination_in_published_data() -> None:
    folder = need_human_data()
    raw = np.load(pairs_path(folder, "Pr-Privileged"), allow_pickle=False)
    d = load_human_condition(folder, "Pr-Privileged", MDP)
    padded = (raw[:, 0, 1:] == 0).all(axis=2)
    assert padded.any()
    before = d.first.states[:, :-1]
    assert MDP.terminal_mask[before[padded]].all()


# ----------------------------------------------------------------------------- hand-made files

W = SHAPE[1]
# Valid pairs on the delivery task (cells (row, col), moves (d_row, d_col)).
GOOD_PAIRS = np.array(
    [
        [
            [[0, 0], [-1, 0], [0, 1], [0, 1]],
            [[8, 8], [0, 1], [0, 0], [0, 0]],
        ],  # bump, right, right | goal, padding
        [[[4, 4], [1, 0], [1, 0], [0, -1]], [[9, 0], [0, 1], [-1, 0], [0, 1]]],
        [
            [[5, 3], [0, 1], [0, 1], [1, 0]],
            [[1, 3], [1, 0], [0, -1], [1, 0]],
        ],  # ... | down, left -> sheep (2, 2), then a move
    ],
    dtype=np.int64,
)
GOOD_Y = np.array([1.0, 0.0, 0.5])


def write(folder: Path, condition: str = "Test", pairs: object = GOOD_PAIRS, y: object = GOOD_Y) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    if pairs is not None:
        np.save(pairs_path(folder, condition), pairs)
    if y is not None:
        np.save(labels_path(folder, condition), y)
    return folder


def test_hand_made_condition(tmp_path: Path) -> None:
    folder = write(tmp_path / "data")
    assert find_human_conditions(folder) == ["Test"]
    d = load_human_condition(folder, "Test", MDP)
    np.testing.assert_array_equal(d.labels, [0.0, 1.0, 0.5])
    g = 8 * W + 9
    np.testing.assert_array_equal(d.second.states[0], [8 * W + 8, g, g, g])
    np.testing.assert_array_equal(d.first.states[0], [0, 0, 1, 2])
    np.testing.assert_array_equal(d.first.actions[0], [0, 3, 3])
    stats = SegmentStatistics.from_mdp(MDP, gamma=1.0)
    np.testing.assert_array_equal(stats.partial_return(d.second)[:1], [50.0])
    np.testing.assert_array_equal(stats.partial_return(d.first)[:1], [-4.0])
    # (4,4) down (5,4), down (6,4) road block, left (6,3) sheep: −1 −2 −50.
    np.testing.assert_array_equal(d.first.states[1], [44, 54, 64, 63])
    assert stats.partial_return(d.first)[1] == -53
    # (1,3) down (2,3), left (2,2) sheep, then an ordinary move inside the absorbing state.
    np.testing.assert_array_equal(d.second.states[2], [13, 23, 22, 22])
    assert stats.partial_return(d.second)[2] == -51


def bad_pairs(fn) -> np.ndarray:  # type: ignore[no-untyped-def]
    p = GOOD_PAIRS.copy()
    fn(p)
    return p


BAD_CASES = [
    # (pairs, y, file the message names, problem regex)
    (GOOD_PAIRS[:, :, :, 0], GOOD_Y, "segment_pairs", r"expected shape \(N, 2, L\+1, 2\)"),
    (GOOD_PAIRS.reshape(3, 1, 8, 2), GOOD_Y, "segment_pairs", r"expected shape \(N, 2, L\+1, 2\)"),
    (GOOD_PAIRS.astype(float), GOOD_Y, "segment_pairs", "expected integer cells and moves"),
    (GOOD_PAIRS, GOOD_Y[:, None], "_Y.npy", r"expected shape \(N,\) of labels"),
    (GOOD_PAIRS, np.array([1.0, np.nan, 0.0]), "_Y.npy", "row 1 is nan"),
    (
        GOOD_PAIRS,
        np.array([1.0, 0.0, 1.5]),
        "_Y.npy",
        r"labels must be finite probabilities in \[0, 1\]; row 2",
    ),
    (GOOD_PAIRS, np.array([-1.0, 0.0, 1.0]), "_Y.npy", r"row 0 is -1\.0"),
    (GOOD_PAIRS, GOOD_Y[:2], "_Y.npy", "has 2 labels but .* has 3 pairs"),
    (GOOD_PAIRS[:0], GOOD_Y[:0], "segment_pairs", "contains no preference pairs"),
    (
        bad_pairs(lambda p: p.__setitem__((1, 0, 0), [10, 2])),
        GOOD_Y,
        "segment_pairs",
        r"start cell \(10, 2\) of pair 1 \(segment 0\) is off the 10x10 board",
    ),
    (
        bad_pairs(lambda p: p.__setitem__((2, 1, 0), [3, -1])),
        GOOD_Y,
        "segment_pairs",
        r"start cell \(3, -1\) of pair 2 \(segment 1\) is off",
    ),
    (
        bad_pairs(lambda p: p.__setitem__((1, 1, 0), [8, 9])),
        GOOD_Y,
        "segment_pairs",
        r"start cell \(8, 9\) of pair 1 \(segment 1\) is a terminal or house cell",
    ),
    (
        bad_pairs(lambda p: p.__setitem__((0, 0, 0), [3, 4])),
        GOOD_Y,
        "segment_pairs",
        r"start cell \(3, 4\) of pair 0 \(segment 0\) is a terminal or house cell",
    ),
    (
        bad_pairs(lambda p: p.__setitem__((2, 0, 2), [1, 1])),
        GOOD_Y,
        "segment_pairs",
        r"move 2 of pair 2 \(segment 0\) is \(1, 1\), not one of",
    ),
    (
        bad_pairs(lambda p: p.__setitem__((1, 1, 3), [0, 2])),
        GOOD_Y,
        "segment_pairs",
        r"move 3 of pair 1 \(segment 1\) is \(0, 2\)",
    ),
    (
        bad_pairs(lambda p: p.__setitem__((1, 0, 2), [0, 0])),
        GOOD_Y,
        "segment_pairs",
        r"move 2 of pair 1 \(segment 0\) is \(0, 0\) padding but the segment has not entered a terminal",
    ),
]


@pytest.mark.parametrize(("pairs", "y", "which", "message"), BAD_CASES)
def test_refuses_bad_data(tmp_path: Path, pairs: np.ndarray, y: np.ndarray, which: str, message: str) -> None:
    folder = write(tmp_path / "bad", pairs=pairs, y=y)
    with pytest.raises(ValueError, match=message) as info:
        load_human_condition(folder, "Test", MDP)
    assert which in str(info.value).split(":")[0]


def test_refuses_broken_files(tmp_path: Path) -> None:
    folder = write(tmp_path / "d")
    p = pairs_path(folder, "Test")
    y = labels_path(folder, "Test")

    y.write_bytes(b"")
    with pytest.raises(ValueError, match=r"Test_full_filtered_Y\.npy: empty file"):
        load_human_condition(folder, "Test", MDP)

    np.save(y, np.array([{"a": 1}, None, 2], dtype=object), allow_pickle=True)
    with pytest.raises(ValueError, match=r"Test_full_filtered_Y\.npy: contains pickled objects"):
        load_human_condition(folder, "Test", MDP)

    np.save(y, GOOD_Y)
    data = p.read_bytes()
    p.write_bytes(data[: len(data) - 20])
    with pytest.raises(
        ValueError,
        match=r"segment_pairs\.npy: truncated \.npy data \(the header declares 384 bytes, it holds 364\)",
    ):
        load_human_condition(folder, "Test", MDP)

    p.write_bytes(b"garbage that is not numpy")
    with pytest.raises(ValueError, match=r"segment_pairs.npy: not a \.npy file"):
        load_human_condition(folder, "Test", MDP)

    p.unlink()
    with pytest.raises(ValueError, match=r"segment_pairs\.npy: file not found"):
        load_human_condition(folder, "Test", MDP)
    assert unpaired_human_files(folder) == [y]
    assert find_human_conditions(folder) == []

    with pytest.raises(ValueError, match="not a directory"):
        find_human_conditions(tmp_path / "nope")
    with pytest.raises(ValueError, match="not a directory"):
        load_human_condition(tmp_path / "nope", "Test", MDP)


def test_refuses_a_smaller_board_or_a_stochastic_mdp(tmp_path: Path) -> None:
    """The grid comes from the MDP itself (no grid_shape argument): cells off a smaller board are refused."""
    folder = write(tmp_path / "d")
    small = compile_board(Board.from_strings(delivery_task().to_strings()[5:]))
    with pytest.raises(ValueError, match=r"off the 5x10 board"):
        load_human_condition(folder, "Test", small)
    with pytest.raises(ValueError, match="needs a deterministic MDP"):
        load_human_condition(folder, "Test", compile_board(delivery_task(), slip=0.1))


def test_load_human_data(tmp_path: Path) -> None:
    folder = write(tmp_path / "d")
    write(folder, condition="Other", pairs=GOOD_PAIRS[:2], y=GOOD_Y[:2])
    data = load_human_data(folder, MDP)
    assert sorted(data) == ["Other", "Test"] and len(data["Other"]) == 2
    labels_path(folder, "Other").unlink()
    with pytest.raises(ValueError, match=r"Other_full_filtered_segment_pairs\.npy: has no matching"):
        load_human_data(folder, MDP)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="empty: no human preference data"):
        load_human_data(empty, MDP)


def test_segments_from_moves_known_answer_and_bad_shapes() -> None:
    cells = np.array([[0, 0], [8, 8]])
    moves = np.array([[[-1, 0], [0, 1], [0, 1]], [[0, 1], [0, 0], [0, 0]]])
    states, actions = segments_from_moves(cells, moves, MDP)
    # (0, 0): up bumps, right to (0, 1), right to (0, 2); (8, 8): right into the goal, then padding.
    np.testing.assert_array_equal(states, [[0, 0, 1, 2], [88, 89, 89, 89]])
    np.testing.assert_array_equal(actions, [[0, 3, 3], [3, 0, 0]])
    for bad_cells, bad_moves, message in (
        (np.zeros((2, 3), dtype=int), moves, r"cells must have shape \(M, 2\)"),
        (cells, moves[:1], r"moves must have shape \(2, L, 2\)"),
        (cells, moves[:, :, 0], r"moves must have shape \(2, L, 2\)"),
        (cells, moves[:, :0], r"with L >= 1"),
        (cells + 0.5, moves, "cells must be integers"),
    ):
        with pytest.raises(ValueError, match=message):
            segments_from_moves(bad_cells, bad_moves, MDP, where="x.npy")
