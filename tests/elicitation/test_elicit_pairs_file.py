"""`train.py elicit --pairs FILE` with hostile files: each is one `error:` line naming the file, exit 2,
and no database is created. Well-formed variants (Fortran order, big-endian, small dtypes, stored
members) are read as the same pairs."""

from __future__ import annotations

import io
import os
import struct
import zipfile
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from elicit_helpers import count

import train
from delivery_env import delivery_task
from elicitation import PairPool
from rlhf.datasets import PreferenceDataset
from rlhf.segments import Segments

BOARD = delivery_task()
STATES = np.array([[88, 89, 89, 89], [87, 86, 87, 88]])
ACTIONS = np.array([[3, 0, 0], [2, 3, 3]])


def arrays(**changes) -> dict[str, np.ndarray]:
    """The arrays PreferenceDataset.save writes for a valid two-pair file, with ``changes``."""
    out = {
        "format_version": np.array(1, dtype=np.int64),
        "first_states": STATES,
        "first_actions": ACTIONS,
        "second_states": STATES[::-1].copy(),
        "second_actions": ACTIONS[::-1].copy(),
        "labels": np.array([1.0, 0.0]),
        "metadata": np.array(['{"condition": "test"}']),
    }
    out.update(changes)
    return {k: v for k, v in out.items() if v is not None}


def npy(arr: np.ndarray, *, allow_pickle: bool = False) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.asanyarray(arr), allow_pickle=allow_pickle)
    return buf.getvalue()


def header_only(descr: str, shape: tuple, fortran: bool = False) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": descr, "fortran_order": fortran, "shape": shape})
    return buf.getvalue()


def write_zip(
    path: Path, members: dict[str, bytes] | list[tuple[str, bytes]], method=zipfile.ZIP_DEFLATED
) -> Path:
    items = members.items() if isinstance(members, dict) else members
    with zipfile.ZipFile(path, "w", method) as zf:
        for name, data in items:
            zf.writestr(name, data)
    return path


def members(**changes) -> dict[str, bytes]:
    """The .npy members of a valid file; a value of bytes replaces a member, None removes it."""
    out = {f"{k}.npy": npy(v) for k, v in arrays().items()}
    for k, v in changes.items():
        if v is None:
            out.pop(f"{k}.npy")
        else:
            out[f"{k}.npy"] = v if isinstance(v, bytes) else npy(v)
    return out


def patch_central(path: Path, name: str, *, size: int | None = None, flags: int | None = None) -> Path:
    """Rewrite the central-directory entry of ``name``: its uncompressed size or its flag bits."""
    data = bytearray(path.read_bytes())
    pos = 0
    while (pos := data.find(b"PK\x01\x02", pos)) >= 0:
        n = struct.unpack_from("<H", data, pos + 28)[0]
        if data[pos + 46 : pos + 46 + n] == name.encode():
            if size is not None:
                struct.pack_into("<I", data, pos + 24, size)
            if flags is not None:
                struct.pack_into("<H", data, pos + 8, flags)
        pos += 4
    path.write_bytes(bytes(data))
    return path


def valid(path: Path) -> Path:
    PreferenceDataset(
        Segments(STATES, ACTIONS), Segments(STATES[::-1], ACTIONS[::-1]), np.array([1.0, 0.0])
    ).save(path)
    return path


# --------------------------------------------------------------------------- the hostile files


def _dir(p: Path) -> Path:
    p.mkdir()
    return p


def _fifo(p: Path) -> Path:
    os.mkfifo(p)
    return p


def _device(p: Path) -> Path:
    p.symlink_to("/dev/zero")
    return p


def _truncated(p: Path) -> Path:
    data = valid(p).read_bytes()
    p.write_bytes(data[: len(data) // 2])
    return p


def _crc(p: Path) -> Path:
    write_zip(p, members(), zipfile.ZIP_STORED)
    data = bytearray(p.read_bytes())
    i = data.find(b"\x93NUMPY", data.find(b"labels.npy")) + 120  # inside labels' data
    data[i] ^= 0xFF
    p.write_bytes(bytes(data))
    return p


def _huge_header(p: Path) -> Path:
    big = b"\x93NUMPY\x02\x00" + struct.pack("<I", 200_000) + b"{" + b" " * 199_998 + b"\n"
    return write_zip(p, members(labels=big))


def _nested_header(p: Path) -> Path:
    shape = "(" * 500 + ")" * 500
    header = f"{{'descr': '<f8', 'fortran_order': False, 'shape': {shape}, }}".encode()
    raw = b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header) + 1) + header + b"\n"
    return write_zip(p, members(labels=raw))


def _bomb_declared(p: Path) -> Path:
    write_zip(p, members())
    return patch_central(p, "labels.npy", size=2**31)


def _bomb_lying(p: Path) -> Path:
    # 20 MB of zeros deflate to ~20 kB; the archive says the member is 200 bytes.
    payload = header_only("<f8", (2_500_000,)) + bytes(20_000_000)
    write_zip(p, members(labels=payload))
    return patch_central(p, "labels.npy", size=200)


def _encrypted(p: Path) -> Path:
    write_zip(p, members())
    return patch_central(p, "first_states.npy", flags=0x1)


def _duplicate(p: Path) -> Path:
    items = list(members().items())
    bad = ("first_states.npy", npy(np.array([[0, 0, 0, 0], [0, 0, 0, 0]])))
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # zipfile warns about the duplicate name
        return write_zip(p, [*items, bad])


def _many(p: Path) -> Path:
    return write_zip(p, {**members(), **{f"x{i}.npy": b"" for i in range(100)}})


def _npz(**changes) -> Callable[[Path], Path]:
    def build(p: Path) -> Path:
        return write_zip(p, members(**changes))

    return build


HOSTILE: list[tuple[str, Callable[[Path], Path], str]] = [
    ("a directory", _dir, "is a directory"),
    ("a named pipe (would block a reader)", _fifo, "not a regular file"),
    ("a device (endless)", _device, "not a regular file"),
    ("an empty file", lambda p: (p.write_bytes(b""), p)[1], "empty file"),
    ("a single .npy", lambda p: (p.write_bytes(npy(STATES)), p)[1], "a single .npy array"),
    ("text", lambda p: (p.write_text("first,second\n1,2\n"), p)[1], "not an .npz archive"),
    ("a truncated archive", _truncated, "corrupt or truncated"),
    (
        "a member without the .npy header",
        _npz(labels=b"plain bytes, no header"),
        "member 'labels.npy': not a .npy file",
    ),
    (
        "a header claiming 2**37 float64 labels",
        _npz(labels=header_only("<f8", (2**37,))),
        "(1,099,511,627,776 bytes), more than the 134,217,728-byte limit of one array",
    ),
    (
        "a header claiming 2**62 states",
        _npz(first_states=header_only("<i8", (2**31, 2**31))),
        "more than the 134,217,728-byte limit of one array",
    ),
    ("a negative dimension", _npz(labels=header_only("<f8", (-5,))), "bad .npy header (negative dimension"),
    ("a 200 kB header", _huge_header, ".npy header longer than the 10,000-byte limit"),
    ("a 500-deep nested header", _nested_header, "bad .npy header"),
    (
        "an .npy of format 9.0",
        _npz(labels=b"\x93NUMPY\x09\x00" + b"\x00" * 64),
        "format version 9.0, expected",
    ),
    (
        "pickled objects",
        _npz(labels=npy(np.array([{"a": 1}, None], dtype=object), allow_pickle=True)),
        "pickle",
    ),
    ("a structured dtype", _npz(labels=np.zeros(2, dtype=[("a", "<f8")])), "structured"),
    (
        "a deflate bomb (declared 2 GiB)",
        _bomb_declared,
        "the zip directory declares 2,147,483,648 bytes uncompressed",
    ),
    (
        "a deflate bomb (lies about its size)",
        _bomb_lying,
        "corrupt or truncated member (BadZipFile: Bad CRC-32",
    ),
    ("a CRC mismatch", _crc, "corrupt or truncated member (BadZipFile"),
    ("an encrypted member", _encrypted, "encrypted"),
    ("duplicate member names", _duplicate, "member 'first_states.npy': appears more than once"),
    ("100 extra members", _many, "107 members, more than the limit of 64"),
    ("a bzip2 member", lambda p: write_zip(p, members(), zipfile.ZIP_BZIP2), "compression method 12"),
    (
        "uint64 states of 2**63 + 5",
        _npz(first_states=np.full((2, 4), 2**63 + 5, dtype=np.uint64)),
        "out of range",
    ),
    (
        "uint64 states of 2**64 - 1",
        _npz(second_states=np.full((2, 4), 2**64 - 1, dtype=np.uint64)),
        "18446744073709551615",
    ),
    ("negative int8 states", _npz(first_states=np.full((2, 4), -3, dtype=np.int8)), "state -3 in pair 0"),
    (
        "state 100 (one past the board)",
        _npz(first_states=np.array([[88, 89, 89, 89], [87, 86, 87, 100]])),
        "state 100 in pair 1 is out of range, expected 0..99",
    ),
    ("action 4", _npz(first_actions=np.array([[3, 0, 0], [2, 3, 4]])), "action 4 in pair 1"),
    ("float states", _npz(first_states=STATES.astype(np.float64)), "2-D integer array"),
    ("bool actions", _npz(first_actions=ACTIONS.astype(bool)), "2-D integer array"),
    ("1-D states", _npz(first_states=STATES.ravel()), "2-D integer array"),
    ("complex labels", _npz(labels=np.array([1j, 0j])), "labels must be"),
    ("labels of the wrong length", _npz(labels=np.array([1.0])), "labels must be 2 numbers"),
    (
        "first and second of different sizes",
        _npz(second_states=STATES[:1], second_actions=ACTIONS[:1]),
        "same number",
    ),
    (
        "states not one longer than actions",
        _npz(first_states=STATES[:, :3]),
        "do not match (N, L+1) and (N, L)",
    ),
    (
        "no pairs",
        _npz(
            **{
                k: np.zeros((0, 4 - k.endswith("actions")), dtype=np.int64)
                for k in ("first_states", "first_actions", "second_states", "second_actions")
            },
            labels=np.zeros(0),
        ),
        "no pairs",
    ),
    (
        "100,000 nested brackets in the metadata",
        _npz(metadata=np.array(["[" * 100_000 + "]" * 100_000])),
        "metadata: JSON nested 100000 levels deep, more than the limit of 64",
    ),
    ("metadata that is not JSON", _npz(metadata=np.array(["{not json"])), "metadata: not valid JSON"),
    ("metadata that is a list", _npz(metadata=np.array(["[1, 2]"])), "JSON object"),
    ("metadata as bytes", _npz(metadata=np.array([b"{}"])), "one JSON string"),
    ("no labels", _npz(labels=None), "missing keys ['labels']"),
    ("format_version 2", _npz(format_version=np.array(2)), "unsupported format_version 2"),
    ("a float format_version", _npz(format_version=np.array(1.0)), "integer scalar"),
    (
        "data shorter than its header",
        _npz(labels=header_only("<f8", (2,)) + b"\x00" * 8),
        "truncated .npy data (the header declares 16 bytes, it holds 8)",
    ),
    (
        "data longer than its header",
        _npz(labels=npy(np.zeros(2)) + b"\x00" * 8),
        "extra bytes after the .npy data (the header declares 16 bytes, it holds 24)",
    ),
    (
        "a path that teleports",
        _npz(first_states=np.array([[88, 0, 1, 2], [87, 86, 87, 88]])),
        "cannot reach state",
    ),
    (
        "a path from a house",
        _npz(first_states=np.array([[34, 34, 34, 34], [87, 86, 87, 88]])),
        "house, goal or sheep",
    ),
]


@pytest.mark.parametrize("name, build, message", HOSTILE, ids=[h[0] for h in HOSTILE])
def test_a_hostile_pairs_file_is_one_error_line_and_exit_2(tmp_path, capsys, name, build, message):
    path = build(tmp_path / "pairs.npz")
    db = tmp_path / "study.sqlite"
    rc = train.main(["elicit", "--db", str(db), "--pairs", str(path), "--n-pairs", "1", "--dry-run"])
    out, err = capsys.readouterr()
    assert rc == 2, out + err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert str(path) in lines[0] and message in lines[0], lines[0]
    assert not db.exists()  # nothing half-written


def _same(path: Path) -> None:
    pool = PairPool.from_dataset(path)
    np.testing.assert_array_equal(pool.first.states, STATES)
    np.testing.assert_array_equal(pool.first.actions, ACTIONS)
    np.testing.assert_array_equal(pool.second.states, STATES[::-1])


@pytest.mark.parametrize(
    "variant",
    [
        {k: np.asfortranarray(v) for k, v in arrays().items() if v.ndim == 2},
        {k: v.astype(">i8") for k, v in arrays().items() if v.ndim == 2},
        {k: v.astype(np.uint8) for k, v in arrays().items() if v.ndim == 2},
        {"labels": np.array([1, 0], dtype=np.int64)},
    ],
    ids=["fortran order", "big-endian", "uint8", "integer labels"],
)
def test_well_formed_variants_are_read_as_the_same_pairs(tmp_path, variant):
    path = write_zip(tmp_path / "pairs.npz", members(**variant))
    _same(path)
    assert variant["labels" if "labels" in variant else "first_states"].dtype  # the variant was written


def test_files_written_by_the_package_are_read_stored_or_compressed(tmp_path):
    _same(valid(tmp_path / "a.npz"))
    _same(write_zip(tmp_path / "b.npz", members(), zipfile.ZIP_STORED))
    db = tmp_path / "s.sqlite"
    assert (
        train.main(
            ["elicit", "--db", str(db), "--pairs", str(tmp_path / "a.npz"), "--n-pairs", "2", "--dry-run"]
        )
        == 0
    )
    assert count(db, "pairs") == 2


def test_the_lying_bomb_is_refused_without_inflating_it(tmp_path):
    """The member inflates to 20 MB but claims 200 bytes: at most the claimed bytes are ever produced."""
    path = _bomb_lying(tmp_path / "bomb.npz")
    assert path.stat().st_size < 100_000
    with zipfile.ZipFile(path) as zf, zf.open("labels.npy") as f:
        with pytest.raises(zipfile.BadZipFile):
            f.read()  # zipfile stops at the declared size and fails the CRC check
    with pytest.raises(ValueError, match=r"member 'labels\.npy': corrupt or truncated member \(BadZipFile"):
        PairPool.from_dataset(path)
    assert len(zlib.compress(bytes(20_000_000))) < 100_000
