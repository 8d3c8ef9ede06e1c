"""The domain-free part of the published human-format importer (rlhf.human): file names, label
direction, shape checks, the decoder contract and pair-wise error messages. The delivery-grid decoder
is tested with the delivery package's tests (test_human_data.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from rlhf.human import (
    find_human_conditions,
    labels_path,
    load_human_condition,
    load_human_data,
    pairs_path,
    unpaired_human_files,
)


def line_decoder(
    starts: NDArray[np.int64], moves: NDArray[np.int64], where: str
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """A 1-D world of 10 cells: state = start[0]; move (0, +1) is action 1 (right), (0, -1) action 0."""
    if (starts[:, 0] >= 10).any():
        k = int(np.flatnonzero(starts[:, 0] >= 10)[0])
        raise ValueError(f"{where}: start of row {k} is off the line")
    actions = (moves[:, :, 1] > 0).astype(np.int64)
    states = np.concatenate([starts[:, :1], starts[:, :1] + np.cumsum(moves[:, :, 1], axis=1)], axis=1)
    return states.astype(np.int64), actions


def write(folder: Path, condition: str, pairs: NDArray[np.int64], y: NDArray[np.float64]) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    np.save(pairs_path(folder, condition), pairs)
    np.save(labels_path(folder, condition), y)
    return folder


PAIRS = np.array(
    [
        [[[2, 0], [0, 1], [0, 1]], [[5, 0], [0, -1], [0, 1]]],
        [[[0, 0], [0, 1], [0, -1]], [[9, 0], [0, -1], [0, -1]]],
    ]
)


def test_labels_are_one_minus_y_and_the_decoder_gives_the_segments(tmp_path: Path) -> None:
    folder = write(tmp_path, "C", PAIRS, np.array([1.0, 0.5]))
    d = load_human_condition(folder, "C", line_decoder)
    np.testing.assert_array_equal(d.labels, [0.0, 0.5])  # Y = 1: the second segment was preferred
    np.testing.assert_array_equal(d.first.states, [[2, 3, 4], [0, 1, 0]])
    np.testing.assert_array_equal(d.second.actions, [[0, 1], [0, 0]])
    assert d.metadata == {"condition": "C", "source": "C_full_filtered_segment_pairs.npy", "format": "human"}
    assert find_human_conditions(folder) == ["C"] and unpaired_human_files(folder) == []
    assert sorted(load_human_data(folder, line_decoder)) == ["C"]


def test_decoder_errors_are_reported_by_pair_and_segment(tmp_path: Path) -> None:
    bad = PAIRS.copy()
    bad[1, 1, 0, 0] = 12  # pair 1, second segment: flattened row 3
    folder = write(tmp_path, "C", bad, np.array([1.0, 0.0]))
    with pytest.raises(
        ValueError, match=r"C_full_filtered_segment_pairs\.npy: start of pair 1 \(segment 1\)"
    ):
        load_human_condition(folder, "C", line_decoder)


def test_shape_and_label_refusals_name_the_file(tmp_path: Path) -> None:
    folder = write(tmp_path / "a", "C", PAIRS[:, :, :, :1], np.array([1.0, 0.0]))
    with pytest.raises(ValueError, match=r"segment_pairs\.npy: expected shape \(N, 2, L\+1, 2\)"):
        load_human_condition(folder, "C", line_decoder)
    folder = write(tmp_path / "b", "C", PAIRS, np.array([1.0]))
    with pytest.raises(ValueError, match=r"Y\.npy: has 1 labels but .* has 2 pairs"):
        load_human_condition(folder, "C", line_decoder)
    folder = write(tmp_path / "c", "C", PAIRS.astype(float), np.array([1.0, 0.0]))
    with pytest.raises(ValueError, match="expected integer cells and moves"):
        load_human_condition(folder, "C", line_decoder)
    labels_path(folder, "C").unlink()
    with pytest.raises(ValueError, match="has no matching segment_pairs/Y partner"):
        load_human_data(folder, line_decoder)
