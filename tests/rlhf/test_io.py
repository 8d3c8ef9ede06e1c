"""Atomic writes: all or nothing, no temporary files left, and the permissions a plain open() gives."""

from __future__ import annotations

import os
import re
import stat
from pathlib import Path

import numpy as np
import pytest

from rlhf.io import atomic_open, write_json, write_npz


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def test_files_get_the_mode_of_a_plain_open(tmp_path: Path) -> None:
    with open(tmp_path / "plain.txt", "w") as f:
        f.write("x")
    write_json(tmp_path / "a.json", {"x": 1})
    write_npz(tmp_path / "a.npz", x=np.arange(3))
    expected = 0o666 & ~_umask()
    assert stat.S_IMODE((tmp_path / "plain.txt").stat().st_mode) == expected
    for name in ("a.json", "a.npz"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == expected, name


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / "r.json"
    write_json(target, {"old": True})
    with pytest.raises(RuntimeError):
        with atomic_open(target) as f:
            f.write('{"new": ')
            raise RuntimeError("interrupted")
    assert target.read_text() == '{\n  "old": true\n}\n'
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]
    with pytest.raises(TypeError, match="object"):
        write_npz(tmp_path / "o.npz", x=np.array([{}], dtype=object))
    assert not (tmp_path / "o.npz").exists()


# --------------------------------------------------------------------------- safe reading

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from rlhf.io import (  # noqa: E402
    ReadLimits,
    check_int_range,
    json_depth,
    loads_json,
    read_json,
    read_npy,
    read_npz,
)

INT_DTYPES = ["int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64"]


@settings(max_examples=200, deadline=None)
@given(
    dtype=st.sampled_from(INT_DTYPES),
    data=st.data(),
    low=st.integers(-(2**64), 2**64),
    span=st.integers(0, 2**65),
)
def test_check_int_range_is_exact_in_every_dtype(
    dtype: str, data: st.DataObject, low: int, span: int
) -> None:
    """Compared as exact integers, whatever the dtype: no wrap, no float rounding."""
    info = np.iinfo(dtype)
    values = data.draw(st.lists(st.integers(int(info.min), int(info.max)), min_size=1, max_size=6))
    arr = np.array(values, dtype=dtype)
    high = low + span
    top = min(high, int(np.iinfo(np.int64).max))  # ids come back as int64: nothing above fits
    bad = [i for i, v in enumerate(values) if v < low or v > top]
    if bad:
        with pytest.raises(ValueError, match=rf"found {values[bad[0]]} at index {bad[0]}$"):
            check_int_range(arr, "x", low, high)
    else:
        out = check_int_range(arr, "x", low, high)
        assert out.dtype == np.int64 and out.tolist() == values


def test_check_int_range_refuses_non_integers() -> None:
    for arr in (np.array([1.0, 2.0]), np.array([True]), np.array(["1"])):
        with pytest.raises(ValueError, match="expected integers, got dtype"):
            check_int_range(arr, "ids", 0, 10)
    with pytest.raises(ValueError, match=r"found 18446744073709551615 at index \(1, 0\)"):
        check_int_range(np.array([[0], [2**64 - 1]], dtype=np.uint64), "ids", 0, 2**64)


def test_json_bounds() -> None:
    assert json_depth('{"a": [1, {"b": "[[[[["}]}') == 3  # brackets inside strings do not count
    assert json_depth(r'["\"[[[", []]') == 2
    assert loads_json('{"a": [1, 2]}', "m") == {"a": [1, 2]}
    with pytest.raises(ValueError, match="m: JSON nested 65 levels deep, more than the limit of 64"):
        loads_json("[" * 65 + "]" * 65, "m")
    loads_json("[" * 64 + "]" * 64, "m")
    with pytest.raises(ValueError, match="more than the limit of 10"):
        loads_json('"' + "x" * 20 + '"', "m", max_chars=10)
    with pytest.raises(ValueError, match=r"m: not valid JSON \(Infinity is not a JSON number\)"):
        loads_json("[Infinity]", "m")
    with pytest.raises(ValueError, match=r"m: not valid JSON \(Expecting value at line 1 column 1\)"):
        loads_json("", "m")


def test_json_bytes_are_bounded_before_decoding() -> None:
    assert loads_json('{"é": [1]}'.encode(), "m") == {"é": [1]}
    with pytest.raises(
        ValueError, match=r"^m: 41 bytes, more than JSON text within the limit of 10 characters"
    ):
        loads_json(b" " * 41, "m", max_chars=10)
    with pytest.raises(ValueError, match=r"^m: JSON text of 11 characters, more than the limit of 10$"):
        loads_json(b" " * 11, "m", max_chars=10)
    with pytest.raises(ValueError, match=r"^m: not UTF-8 text \(invalid start byte at byte 1\)$"):
        loads_json(b"[\xff]", "m")


def test_read_json(tmp_path: Path) -> None:
    p = tmp_path / "c.json"
    p.write_text('{"x": 1}')
    assert read_json(p) == {"x": 1}
    p.write_bytes(b"\xff\xfe")
    with pytest.raises(ValueError, match=r"c\.json: not UTF-8 text \(invalid start byte at byte 0\)$"):
        read_json(p)
    p.write_text("[" + " " * 50 + "]")
    with pytest.raises(ValueError, match=r"c\.json: 52 bytes, more than JSON text within the limit of 10 "):
        read_json(p, max_chars=10)
    with pytest.raises(ValueError, match=r"nope\.json: cannot read"):
        read_json(tmp_path / "nope.json")


def test_read_npy_and_npz_round_trip_and_limits(tmp_path: Path) -> None:
    arrays = {
        "i": np.arange(12, dtype=">i4").reshape(3, 4),
        "f": np.asfortranarray(np.linspace(0, 1, 6).reshape(2, 3)),
        "b": np.array([True, False]),
        "s": np.array(["héllo", "x"]),
        "e": np.zeros((0, 3)),
    }
    np.savez_compressed(tmp_path / "a.npz", **arrays)  # type: ignore[arg-type]
    got = read_npz(tmp_path / "a.npz")
    assert sorted(got) == sorted(arrays)
    for k, v in arrays.items():
        np.testing.assert_array_equal(got[k], v)
        assert got[k].dtype.isnative and got[k].shape == v.shape
    np.save(tmp_path / "a.npy", arrays["f"])
    np.testing.assert_array_equal(read_npy(tmp_path / "a.npy"), arrays["f"])
    small = ReadLimits(max_array_bytes=40)
    with pytest.raises(
        ValueError, match=r"member 'i\.npy': header declares shape \(3, 4\) of >i4 \(48 bytes\)"
    ):
        read_npz(tmp_path / "a.npz", limits=small)
    with pytest.raises(ValueError, match=r"a\.npy: header declares shape \(2, 3\) of float64 \(48 bytes\)"):
        read_npy(tmp_path / "a.npy", limits=small)
    with pytest.raises(
        ValueError, match=r"member .b\.npy.: dtype bool refused; expected a plain signed integer, float array"
    ):
        read_npz(tmp_path / "a.npz", kinds=frozenset("if"))
    with pytest.raises(ValueError, match="max_members: expected a positive integer"):
        ReadLimits(max_members=0)


@pytest.mark.parametrize(
    "content, message",
    [
        (b"\x93NUM", r"truncated \.npy file \(it ends before its header is complete\)"),
        (b"\x93NUMPY\x01", r"truncated \.npy file \(it ends before its header is complete\)"),
        (
            b"hello, not numpy",
            r"not a \.npy file \(expected the magic b'\\x93NUMPY', it starts with b'hello,'\)",
        ),
        (b"PK\x05\x06" + bytes(18), r"not a \.npy file \(it is a zip archive, e\.g\. an \.npz\)"),
    ],
)
def test_read_npy_names_what_the_file_starts_with(tmp_path: Path, content: bytes, message: str) -> None:
    path = tmp_path / "a.npy"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=rf"^{re.escape(str(path))}: {message}$"):
        read_npy(path)


# --------------------------------------------------------------------------- what the readers open

from rlhf.io import first_out_of_range, json_default  # noqa: E402


@pytest.mark.parametrize("reader, expected", [(read_npy, "a .npy array"), (read_npz, "an .npz archive")])
def test_readers_open_only_regular_files_within_the_size_limit(tmp_path: Path, reader, expected) -> None:
    folder = tmp_path / "folder.npz"
    folder.mkdir()
    fifo = tmp_path / "fifo.npz"
    os.mkfifo(fifo)  # no writer: an open that waited for one would hang here
    device = tmp_path / "device.npz"
    device.symlink_to("/dev/zero")
    for path, problem in (
        (folder, "is a directory"),
        (fifo, r"not a regular file \(a pipe or a device\?\)"),
        (device, r"not a regular file \(a pipe or a device\?\)"),
    ):
        with pytest.raises(ValueError, match=rf"^{re.escape(str(path))}: {problem}, expected {expected}$"):
            reader(path)
    with pytest.raises(ValueError, match=rf"^{re.escape(str(tmp_path / 'missing.npz'))}: file not found$"):
        reader(tmp_path / "missing.npz")
    good = tmp_path / "good"
    if reader is read_npy:
        np.save(good, np.arange(10))
        good = good.with_suffix(".npy")
    else:
        np.savez(good, x=np.arange(10))
        good = good.with_suffix(".npz")
    size = good.stat().st_size
    assert len(np.atleast_1d(reader(good, limits=ReadLimits(max_file_bytes=size)))) > 0
    with pytest.raises(
        ValueError, match=rf"{size:,} bytes on disk, more than the {size - 1:,}-byte limit of one file"
    ):
        reader(good, limits=ReadLimits(max_file_bytes=size - 1))
    for bad in (0, -1, True, 1.5):
        with pytest.raises(ValueError, match="max_file_bytes: expected a positive integer"):
            ReadLimits(max_file_bytes=bad)  # type: ignore[arg-type]


@settings(max_examples=200, deadline=None)
@given(
    dtype=st.sampled_from(INT_DTYPES),
    data=st.data(),
    low=st.integers(-(2**65), 2**65),
    span=st.integers(-4, 2**66),
)
def test_first_out_of_range_is_the_first_index_in_c_order(
    dtype: str, data: st.DataObject, low: int, span: int
) -> None:
    """Exact in every dtype, for bounds inside and outside the dtype's range (nothing is capped)."""
    info = np.iinfo(dtype)
    rows = data.draw(st.integers(0, 3))
    values = data.draw(
        st.lists(st.integers(int(info.min), int(info.max)), min_size=2 * rows, max_size=2 * rows)
    )
    arr = np.array(values, dtype=dtype).reshape(rows, 2)
    high = low + span
    bad = [i for i, v in enumerate(values) if not low <= v <= high]
    assert first_out_of_range(arr, low, high) == (divmod(bad[0], 2) if bad else None)


def test_first_out_of_range_takes_only_integers() -> None:
    with pytest.raises(TypeError, match="expected an integer array, got dtype float64"):
        first_out_of_range(np.zeros(2), 0, 1)


def test_json_default_writes_numpy_values_and_paths_only() -> None:
    import json

    data = {"a": np.float32(0.5), "b": np.arange(3, dtype=np.uint8), "c": Path("x/y"), "d": np.bool_(True)}
    assert json.loads(json.dumps(data, default=json_default)) == {
        "a": 0.5,
        "b": [0, 1, 2],
        "c": "x/y",
        "d": True,
    }
    with pytest.raises(TypeError, match="cannot write set as JSON"):
        json.dumps({"s": {1}}, default=json_default)
