"""PreferenceDataset: validation, subset/concatenate/swapped, and the .npz format (round trip and refusals)."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rlhf.datasets import FORMAT_VERSION, PreferenceDataset
from rlhf.segments import Segments


def make_dataset(
    n: int = 5, length: int = 3, seed: int = 0, metadata: dict | None = None
) -> PreferenceDataset:
    rng = np.random.default_rng(seed)
    first = Segments(rng.integers(0, 10, (n, length + 1)), rng.integers(0, 4, (n, length)))
    second = Segments(rng.integers(0, 10, (n, length + 1)), rng.integers(0, 4, (n, length)))
    labels = rng.choice([0.0, 0.5, 1.0, 0.25], size=n)
    return PreferenceDataset(first, second, labels, metadata or {"condition": "test", "source": "unit"})


def assert_same(a: PreferenceDataset, b: PreferenceDataset) -> None:
    np.testing.assert_array_equal(a.first.states, b.first.states)
    np.testing.assert_array_equal(a.first.actions, b.first.actions)
    np.testing.assert_array_equal(a.second.states, b.second.states)
    np.testing.assert_array_equal(a.second.actions, b.second.actions)
    np.testing.assert_array_equal(a.labels, b.labels)
    assert a.metadata == b.metadata


# ----------------------------------------------------------------------------- validation


def test_validation_refuses_mismatches() -> None:
    d = make_dataset(4)
    other = make_dataset(3)
    with pytest.raises(ValueError, match="first has 4 segments but second has 3"):
        PreferenceDataset(d.first, other.second, d.labels)
    short = Segments(np.zeros((4, 3), dtype=int), np.zeros((4, 2), dtype=int))
    with pytest.raises(ValueError, match="segment lengths differ"):
        PreferenceDataset(d.first, short, d.labels)
    with pytest.raises(ValueError, match="expected 4 labels"):
        PreferenceDataset(d.first, d.second, np.zeros(3))
    with pytest.raises(ValueError, match="row 2 is nan"):
        PreferenceDataset(d.first, d.second, np.array([0, 1, np.nan, 0.5]))
    with pytest.raises(ValueError, match=r"row 1 is 1\.5"):
        PreferenceDataset(d.first, d.second, np.array([0, 1.5, 1, 0.5]))
    with pytest.raises(ValueError, match=r"row 0 is -0\.1"):
        PreferenceDataset(d.first, d.second, np.array([-0.1, 1, 1, 0.5]))
    with pytest.raises(ValueError, match="1-D"):
        PreferenceDataset(d.first, d.second, np.zeros((4, 1)))
    with pytest.raises(ValueError, match="JSON"):
        PreferenceDataset(d.first, d.second, d.labels, {"x": object()})
    with pytest.raises(ValueError, match="must be Segments"):
        PreferenceDataset(d.first.states, d.second, d.labels)  # type: ignore[arg-type]


def test_arrays_are_read_only_and_metadata_copied() -> None:
    meta = {"condition": "a", "nested": {"k": [1, 2]}}
    d = make_dataset(3, metadata=meta)
    meta["condition"] = "changed"
    assert d.metadata["condition"] == "a"
    with pytest.raises(ValueError):
        d.labels[0] = 0.3
    with pytest.raises(ValueError):
        d.first.states[0, 0] = 1


def test_subset_concatenate_swapped() -> None:
    d = make_dataset(6)
    s = d.subset([4, 1])
    np.testing.assert_array_equal(s.labels, d.labels[[4, 1]])
    np.testing.assert_array_equal(s.first.states, d.first.states[[4, 1]])
    mask = np.array([True, False, True, False, False, True])
    np.testing.assert_array_equal(d.subset(mask).second.actions, d.second.actions[mask])
    assert len(d.subset(slice(1, 3))) == 2
    assert len(d.subset([])) == 0
    with pytest.raises(ValueError, match="boolean mask"):
        d.subset(np.array([True, False]))
    with pytest.raises(ValueError, match="integer indices"):
        d.subset(np.array([0.5]))

    joined = PreferenceDataset.concatenate([d.subset([0, 1, 2]), d.subset([3, 4, 5])])
    assert_same(joined, d)
    mixed = PreferenceDataset.concatenate([d, make_dataset(2, metadata={"condition": "other"})])
    assert len(mixed) == 8 and len(mixed.metadata["parts"]) == 2
    with pytest.raises(ValueError, match="different segment lengths"):
        PreferenceDataset.concatenate([d, make_dataset(2, length=2)])
    with pytest.raises(ValueError, match="at least one"):
        PreferenceDataset.concatenate([])

    sw = d.swapped()
    np.testing.assert_array_equal(sw.first.states, d.second.states)
    np.testing.assert_array_equal(sw.labels, 1.0 - d.labels)
    assert_same(sw.swapped(), d)


def test_check_mdp() -> None:
    d = make_dataset(4)
    d.check_mdp(10, 4)
    with pytest.raises(ValueError, match="out of range"):
        d.check_mdp(5, 4)


# ----------------------------------------------------------------------------- disk


def test_round_trip(tmp_path: Path) -> None:
    d = make_dataset(7, metadata={"condition": "Regret-Privileged", "beta": 0.5, "list": [1, "a"]})
    path = tmp_path / "sub" / "prefs.npz"
    d.save(path)
    assert_same(PreferenceDataset.load(path), d)
    with np.load(path, allow_pickle=False) as z:
        assert int(z["format_version"]) == FORMAT_VERSION
        assert z["metadata"].dtype.kind == "U"
        assert all(z[k].dtype != object for k in z.files)
    assert not [p for p in path.parent.iterdir() if p.name != "prefs.npz"], "temporary files left behind"


@settings(max_examples=25, deadline=None)
@given(
    n=st.integers(0, 12),
    length=st.integers(1, 4),
    seed=st.integers(0, 2**16),
    labels=st.lists(st.floats(0.0, 1.0), min_size=12, max_size=12),
)
def test_round_trip_property(
    tmp_path_factory: pytest.TempPathFactory, n: int, length: int, seed: int, labels: list[float]
) -> None:
    rng = np.random.default_rng(seed)
    d = PreferenceDataset(
        Segments(rng.integers(0, 50, (n, length + 1)), rng.integers(0, 4, (n, length))),
        Segments(rng.integers(0, 50, (n, length + 1)), rng.integers(0, 4, (n, length))),
        np.array(labels[:n]),
        {"seed": seed},
    )
    path = tmp_path_factory.mktemp("rt") / "d.npz"
    d.save(path)
    assert_same(PreferenceDataset.load(path), d)


def _write_npz(path: Path, **overrides: object) -> Path:
    d = make_dataset(4)
    arrays: dict[str, object] = {
        "format_version": np.array(FORMAT_VERSION),
        "first_states": d.first.states,
        "first_actions": d.first.actions,
        "second_states": d.second.states,
        "second_actions": d.second.actions,
        "labels": d.labels,
        "metadata": np.array([json.dumps({"condition": "c"})]),
    }
    for k, v in overrides.items():
        if v is None:
            arrays.pop(k)
        else:
            arrays[k] = v
    np.savez(path, **arrays)  # type: ignore[arg-type]
    return path


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"labels": None}, r"missing keys \['labels'\]"),
        ({"format_version": np.array(99)}, "unsupported format_version 99"),
        ({"format_version": np.array([1, 2])}, "format_version must be an integer scalar"),
        ({"first_states": np.zeros(5, dtype=np.int64)}, "first_states must be a 2-D integer array"),
        ({"second_actions": np.zeros((4, 3))}, "second_actions must be a 2-D integer array"),
        ({"second_actions": np.zeros((4, 2), dtype=np.int64)}, "do not match"),
        (
            {"labels": np.array([0.0, 1.0, 2.0, 0.5])},
            r"labels must be finite probabilities in \[0, 1\]; row 2",
        ),
        ({"labels": np.array([0.0, np.nan, 1.0, 0.5])}, "row 1 is nan"),
        ({"labels": np.zeros(3)}, "expected 4 labels"),
        ({"metadata": np.array(["{not json"])}, r"metadata: not valid JSON \(Expecting property name"),
        ({"metadata": np.array(["[1, 2]"])}, "metadata must be a JSON object"),
        ({"metadata": np.array([1.0])}, "metadata must be one JSON string"),
    ],
)
def test_load_refuses_bad_content(tmp_path: Path, overrides: dict, message: str) -> None:
    path = _write_npz(tmp_path / "bad.npz", **overrides)
    with pytest.raises(ValueError, match=message) as info:
        PreferenceDataset.load(path)
    assert str(path) in str(info.value)


def test_load_refuses_pickles_and_broken_files(tmp_path: Path) -> None:
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, format_version=np.array(1), labels=np.array([{"a": 1}], dtype=object))
    with pytest.raises(ValueError, match="pickled objects") as info:
        PreferenceDataset.load(pickled)
    assert str(pickled) in str(info.value)

    good = tmp_path / "good.npz"
    make_dataset(50).save(good)
    data = good.read_bytes()
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"truncated\.npz: corrupt or truncated"):
        PreferenceDataset.load(truncated)

    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(data[:30] + bytes(len(data) - 30))
    with pytest.raises(ValueError, match=r"corrupt\.npz: corrupt or truncated"):
        PreferenceDataset.load(corrupt)

    empty = tmp_path / "empty.npz"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match=r"empty\.npz: empty file"):
        PreferenceDataset.load(empty)

    npy = tmp_path / "array.npz"
    with open(npy, "wb") as f:
        np.save(f, np.zeros(3))
    with pytest.raises(ValueError, match=r"not an \.npz archive \(it is a single \.npy array\)"):
        PreferenceDataset.load(npy)

    text = tmp_path / "text.npz"
    text.write_text("hello")
    with pytest.raises(ValueError, match=r"text\.npz: not an \.npz archive \(expected a zip archive"):
        PreferenceDataset.load(text)

    with pytest.raises(FileNotFoundError, match=r"missing\.npz"):
        PreferenceDataset.load(tmp_path / "missing.npz")
    assert zipfile.is_zipfile(good)
