"""Hostile input files, table-driven: every crafted file is refused with one clear error.

Each case builds one file (or one human-format pair of files) in the test. Two ways in are checked:

* the library: :meth:`PreferenceDataset.load` (``.npz``) or :func:`delivery_env.human.load_human_condition`
  (human format) raises ``ValueError`` naming the file — or, for the cases marked ``load_ok``, the file
  is a valid dataset that only the board can refuse (a state id out of range, an impossible move);
* the command: ``train.py likelihood --data FOLDER`` prints exactly one ``error:`` line naming the file,
  exits 2, and writes no run folder.

A few cases also run ``python train.py likelihood`` as a real process: no traceback, exit code 2.
"""

from __future__ import annotations

import io
import json
import re
import struct
import subprocess
import sys
import tracemalloc
import warnings
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

import train
from delivery_env import compile_board, delivery_task
from delivery_env.human import load_human_condition
from delivery_env.mdp import ACTION_DELTAS as MOVES
from rlhf.datasets import FORMAT_VERSION, PreferenceDataset
from rlhf.human import labels_path, pairs_path
from rlhf.labelers import make_synthetic_dataset

REPO = Path(__file__).resolve().parents[1]
MDP = compile_board(delivery_task())
H, W = MDP.shape
BASE = make_synthetic_dataset(MDP, 20, np.random.default_rng(0), label_model="regret", noise="noiseless")
N, L = len(BASE), BASE.length
CONDITION = "Hostile"

# --------------------------------------------------------------------------- crafting helpers

MAGIC = b"\x93NUMPY"


def npy(arr: np.ndarray, allow_pickle: bool = False) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=allow_pickle)
    return buf.getvalue()


def npy_raw(header: str, data: bytes = b"", version: tuple[int, int] = (1, 0)) -> bytes:
    """A .npy stream with a hand-written header (padded as numpy pads it)."""
    hb = header.encode("latin1")
    size = 2 if version[0] == 1 else 4
    pad = -(len(MAGIC) + 2 + size + len(hb) + 1) % 64
    hb += b" " * pad + b"\n"
    length = struct.pack("<H", len(hb)) if size == 2 else struct.pack("<I", len(hb))
    return MAGIC + bytes(version) + length + hb + data


def base_arrays() -> dict[str, object]:
    return {
        "format_version": np.array(FORMAT_VERSION, dtype=np.int64),
        "first_states": BASE.first.states,
        "first_actions": BASE.first.actions,
        "second_states": BASE.second.states,
        "second_actions": BASE.second.actions,
        "labels": BASE.labels,
        "metadata": np.array([json.dumps({"condition": CONDITION})]),
    }


def zip_bytes(members: list[tuple[str, bytes]], compression: int = zipfile.ZIP_STORED) -> bytes:
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "Duplicate name": on purpose in one case
        with zipfile.ZipFile(buf, "w", compression=compression) as zf:
            for name, data in members:
                zf.writestr(zipfile.ZipInfo(name), data, compress_type=compression)
    return buf.getvalue()


def npz(
    compression: int = zipfile.ZIP_STORED, extra: list[tuple[str, bytes]] = (), **overrides: object
) -> bytes:  # type: ignore[assignment]
    """The base dataset as .npz bytes with members replaced (array or raw bytes) or removed (None)."""
    arrays = base_arrays()
    for key, value in overrides.items():
        if value is None:
            arrays.pop(key)
        else:
            arrays[key] = value
    members = [(f"{k}.npy", v if isinstance(v, bytes) else npy(np.asarray(v))) for k, v in arrays.items()]
    return zip_bytes([*members, *extra], compression)


def patch_zip(
    data: bytes, member: str, *, flag_bits: int | None = None, file_size: int | None = None
) -> bytes:
    """Rewrite fields of one member in the central directory and its local header."""
    out = bytearray(data)
    name = member.encode()
    pos = 0
    while (pos := out.find(b"PK\x01\x02", pos)) >= 0:  # central directory entries
        n_len = struct.unpack_from("<H", out, pos + 28)[0]
        if bytes(out[pos + 46 : pos + 46 + n_len]) == name:
            local = struct.unpack_from("<I", out, pos + 42)[0]
            if flag_bits is not None:
                struct.pack_into("<H", out, pos + 8, flag_bits)
                struct.pack_into("<H", out, local + 6, flag_bits)
            if file_size is not None:
                struct.pack_into("<I", out, pos + 24, file_size)
                struct.pack_into("<I", out, local + 22, file_size)
        pos += 4
    return bytes(out)


def deflate_bomb(nbytes: int, header_shape: tuple[int, ...] | None = None) -> bytes:
    """An .npz whose ``labels`` member is a .npy header plus ``nbytes`` of zeros, deflated (~1000:1)."""
    shape = header_shape if header_shape is not None else (nbytes // 8,)
    members = [(f"{k}.npy", npy(np.asarray(v))) for k, v in base_arrays().items() if k != "labels"]
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=9) as zf:
        for name, data in members:
            zf.writestr(name, data)
        with zf.open("labels.npy", "w", force_zip64=True) as f:
            f.write(npy_raw(f"{{'descr': '<f8', 'fortran_order': False, 'shape': {shape}, }}"))
            chunk = bytes(1 << 20)
            for _ in range(nbytes >> 20):
                f.write(chunk)
    return buf.getvalue()


def valid_npz() -> bytes:
    return npz()


def human_pairs() -> np.ndarray:
    """The base dataset in the published human format: (N, 2, L+1, 2) start cells and moves."""
    out = np.zeros((N, 2, L + 1, 2), dtype=np.int64)
    for j, seg in enumerate((BASE.first, BASE.second)):
        out[:, j, 0, 0], out[:, j, 0, 1] = np.divmod(seg.states[:, 0], W)
        out[:, j, 1:] = MOVES[seg.actions]
    return out


def human_y() -> np.ndarray:
    return 1.0 - BASE.labels  # Y: 1 = the second segment preferred


def with_pairs(fn: Callable[[np.ndarray], object]) -> np.ndarray:
    p = human_pairs()
    fn(p)
    return p


def first_terminal_start_cell() -> tuple[int, int]:
    s = int(np.flatnonzero(~(np.asarray(MDP.initial_state_dist) > 0))[0])
    return divmod(s, W)


def impossible_transition_states() -> np.ndarray:
    """first_states whose pair 0 moves between two cells that are not neighbours."""
    states = BASE.first.states.copy()
    states[0, 1] = (states[0, 0] + 2 * W + 3) % MDP.n_states
    return states


# --------------------------------------------------------------------------- the table


@dataclass(frozen=True)
class Case:
    id: str
    build: Callable[[], dict[str, bytes]]
    """``{file name: content}`` written into the data folder."""
    message: str
    """Regex the error (the library's and the command's) must match."""
    load_ok: bool = False
    """A valid dataset that only the board refuses (the library loads it)."""

    @property
    def human(self) -> bool:
        return any(name.endswith(".npy") for name in self.build())


def N_(content: bytes | Callable[[], bytes]) -> Callable[[], dict[str, bytes]]:
    """An .npz case: one file x.npz."""
    return lambda: {"x.npz": content() if callable(content) else content}


def H_(pairs: bytes | np.ndarray | None = None, y: bytes | np.ndarray | None = None, *, drop_y: bool = False):  # type: ignore[no-untyped-def]
    """A human-format case: <C>_full_filtered_segment_pairs.npy and <C>_full_filtered_Y.npy."""

    def build() -> dict[str, bytes]:
        p = pairs if pairs is not None else human_pairs()
        yy = y if y is not None else human_y()
        files = {pairs_path(".", CONDITION).name: p if isinstance(p, bytes) else npy(np.asarray(p))}
        if not drop_y:
            files[labels_path(".", CONDITION).name] = yy if isinstance(yy, bytes) else npy(np.asarray(yy))
        return files

    return build


def hdr(descr: str, shape: str) -> str:
    return f"{{'descr': {descr!r}, 'fortran_order': False, 'shape': {shape}, }}"


GOOD = npy(BASE.labels)
U64 = np.uint64
BIG = 2**63 + 5

CASES: list[Case] = [
    # ---- not an archive, broken archives
    Case("empty file", N_(b""), r"x\.npz: empty file"),
    Case(
        "text",
        N_(b"hello, not numpy"),
        r"x\.npz: not an \.npz archive \(expected a zip archive, it starts with b'hell'\)",
    ),
    Case("single npy", N_(npy(np.zeros(3))), r"not an \.npz archive \(it is a single \.npy array\)"),
    Case("truncated zip", N_(lambda: valid_npz()[: len(valid_npz()) // 2]), r"corrupt or truncated \.npz"),
    Case(
        "zeroed zip body",
        N_(lambda: valid_npz()[:30] + bytes(len(valid_npz()) - 30)),
        r"corrupt or truncated",
    ),
    Case("PK then garbage", N_(b"PK\x03\x04" + b"\xff" * 200), r"corrupt or truncated \.npz"),
    Case("empty zip", N_(zip_bytes([])), r"missing keys \['format_version'"),
    Case(
        "too many members",
        N_(lambda: npz(extra=[(f"m{i}.npy", GOOD) for i in range(80)])),
        r"members, more than the limit of 64",
    ),
    Case(
        "duplicate member",
        N_(lambda: npz(extra=[("labels.npy", GOOD)])),
        r"member 'labels\.npy': appears more than once",
    ),
    Case(
        "member without .npy name",
        N_(lambda: npz(extra=[("labels", GOOD)])),
        r"member 'labels': not a \.npy member \(expected only members named <key>\.npy\)",
    ),
    Case("directory member", N_(lambda: npz(extra=[("sub/", b"")])), r"member 'sub/': not a \.npy member"),
    Case(
        "encrypted member",
        N_(lambda: patch_zip(valid_npz(), "labels.npy", flag_bits=1)),
        r"member 'labels\.npy': encrypted",
    ),
    Case("bzip2 member", N_(lambda: npz(compression=zipfile.ZIP_BZIP2)), r"compression method 12 refused"),
    Case("lzma member", N_(lambda: npz(compression=zipfile.ZIP_LZMA)), r"compression method 14 refused"),
    Case(
        "bad CRC",
        N_(
            lambda: (
                lambda d: (
                    d[: d.find(GOOD) + len(GOOD) - 1]
                    + bytes([d[d.find(GOOD) + len(GOOD) - 1] ^ 0xFF])
                    + d[d.find(GOOD) + len(GOOD) :]
                )
            )(valid_npz())
        ),
        r"member 'labels\.npy': corrupt or truncated member \(BadZipFile: Bad CRC-32",
    ),
    Case(
        "deflate bomb (ratio)",
        N_(lambda: deflate_bomb(64 << 20)),
        r"compression ratio .* above the limit of 200:1 \(a zip bomb\?\)",
    ),
    Case(
        "deflate bomb (directory lies)",
        N_(lambda: patch_zip(deflate_bomb(64 << 20), "labels.npy", file_size=4096)),
        r"member 'labels\.npy': corrupt",
    ),
    Case(
        "declared size over the limit",
        N_(lambda: patch_zip(valid_npz(), "labels.npy", file_size=2**31)),
        r"declares 2,147,483,648 bytes uncompressed",
    ),
    Case(
        "declared total over the limit",
        N_(
            lambda: patch_zip(
                patch_zip(
                    patch_zip(valid_npz(), "labels.npy", file_size=400 << 20),
                    "first_states.npy",
                    file_size=400 << 20,
                ),
                "second_states.npy",
                file_size=400 << 20,
            )
        ),
        r"member 'labels\.npy': the zip directory declares 1,258,292,552 bytes uncompressed for the members "
        r"up to this one, more than the 1,073,741,824-byte limit of all arrays together",
    ),
    # ---- members that are not real .npy arrays
    Case(
        "member without npy magic",
        N_(lambda: npz(labels=b"\x01\x02 raw float bytes " * 8)),
        r"member 'labels\.npy': not a \.npy file \(expected the magic .*, it starts with b'\\x01\\x02 raw'\)",
    ),
    Case(
        "magic only",
        N_(lambda: npz(labels=MAGIC)),
        r"member 'labels\.npy': truncated \.npy file \(it ends before its header is complete\)",
    ),
    Case(
        "npy version 9.9",
        N_(lambda: npz(labels=npy_raw(hdr("<f8", "(20,)"), version=(9, 9)))),
        r"bad \.npy header \(format version 9\.9, expected 1\.0 or 2\.0\)",
    ),
    Case(
        "npy version 3.0",
        N_(lambda: npz(labels=npy_raw(hdr("<f8", "(20,)"), version=(3, 0)))),
        r"bad \.npy header \(format version 3\.0, expected 1\.0 or 2\.0\)",
    ),
    Case(
        "header too long",
        N_(lambda: npz(labels=npy_raw("{" + " " * 20000 + "}", version=(2, 0)))),
        r"\.npy header longer than the 10,000-byte limit",
    ),
    Case(
        "header not a dict",
        N_(lambda: npz(labels=npy_raw("[1, 2, 3]"))),
        r"member 'labels\.npy': bad \.npy header \(",
    ),
    Case(
        "header code",
        N_(lambda: npz(labels=npy_raw("__import__('os').system('true')"))),
        r"member 'labels\.npy': bad \.npy header \(",
    ),
    Case(
        "header keys missing",
        N_(lambda: npz(labels=npy_raw("{'descr': '<f8'}"))),
        r"member 'labels\.npy': bad \.npy header \(",
    ),
    Case(
        "header negative shape",
        N_(lambda: npz(labels=npy_raw(hdr("<f8", "(-5,)")))),
        r"bad \.npy header \(negative dimension in shape \(-5,\)\)",
    ),
    Case(
        "header float shape",
        N_(lambda: npz(labels=npy_raw(hdr("<f8", "(2.5,)")))),
        r"member 'labels\.npy': bad \.npy header \(",
    ),
    Case(
        "header bad descr",
        N_(lambda: npz(labels=npy_raw(hdr("<q9", "(20,)")))),
        r"member 'labels\.npy': bad \.npy header \(",
    ),
    Case(
        "header nested shape",
        N_(lambda: npz(labels=npy_raw(hdr("<f8", "(" * 300 + ")" * 300)))),
        r"member 'labels\.npy': bad \.npy header \(",
    ),
    Case(
        "object dtype header",
        N_(lambda: npz(labels=npy_raw(hdr("|O", "(20,)")))),
        r"contains pickled objects",
    ),
    Case(
        "real pickle",
        N_(lambda: npz(labels=npy(np.array([{"a": 1}] * N, dtype=object), allow_pickle=True))),
        r"contains pickled objects",
    ),
    Case(
        "structured dtype",
        N_(lambda: npz(labels=npy(np.zeros(N, dtype=[("a", "<f8")])))),
        r"structured dtype",
    ),
    Case(
        "complex labels",
        N_(lambda: npz(labels=BASE.labels.astype(np.complex128))),
        r"dtype complex128 refused",
    ),
    Case(
        "datetime labels",
        N_(lambda: npz(labels=np.zeros(N, dtype="M8[s]"))),
        r"dtype datetime64\[s\] refused",
    ),
    Case("bytes metadata", N_(lambda: npz(metadata=np.array([b"{}"]))), r"dtype \|S2 refused"),
    Case("void labels", N_(lambda: npz(labels=np.zeros(N, dtype="V8"))), r"dtype \|V8 refused"),
    Case("zero-size dtype", N_(lambda: npz(metadata=npy_raw(hdr("<U0", "(1,)")))), r"zero-size dtype"),
    Case(
        "2**37 float64 labels",
        N_(lambda: npz(labels=npy_raw(hdr("<f8", f"({2**37},)")))),
        r"more than the 536,870,912-byte limit of one array",
    ),
    Case(
        "2**80 elements",
        N_(lambda: npz(labels=npy_raw(hdr("<f8", f"({2**40}, {2**40})")))),
        r"limit of one array",
    ),
    Case(
        "truncated data",
        N_(lambda: npz(labels=npy(BASE.labels)[:-40])),
        r"member 'labels\.npy': truncated \.npy data \(the header declares 160 bytes, it holds 120\)",
    ),
    Case(
        "trailing data",
        N_(lambda: npz(labels=npy(BASE.labels) + b"extra")),
        r"extra bytes after the \.npy data \(the header declares 160 bytes, it holds 165\)",
    ),
    # ---- content: keys and format version
    *[
        Case(f"missing {k}", N_(lambda k=k: npz(**{k: None})), rf"missing keys \['{k}'\]")
        for k in base_arrays()
    ],
    Case("format_version 2", N_(lambda: npz(format_version=np.array(2))), r"unsupported format_version 2"),
    Case(
        "format_version float",
        N_(lambda: npz(format_version=np.array(1.0))),
        r"format_version must be an integer scalar",
    ),
    Case(
        "format_version shape (1,)",
        N_(lambda: npz(format_version=np.array([1]))),
        r"format_version must be an integer scalar",
    ),
    Case(
        "format_version uint64 max",
        N_(lambda: npz(format_version=np.array(2**64 - 1, dtype=U64))),
        r"unsupported format_version 18446744073709551615",
    ),
    # ---- metadata
    Case(
        "metadata not JSON",
        N_(lambda: npz(metadata=np.array(["{not json"]))),
        r"metadata: not valid JSON \(Expecting property name",
    ),
    Case(
        "metadata 100,000 brackets",
        N_(lambda: npz(metadata=np.array(["[" * 100_000 + "]" * 100_000]))),
        r"metadata: JSON nested 100000 levels deep, more than the limit of 64",
    ),
    Case(
        "metadata deep objects",
        N_(lambda: npz(metadata=np.array(['{"a":' * 5000 + "1" + "}" * 5000]))),
        r"JSON nested 5000 levels deep",
    ),
    Case(
        "metadata unclosed brackets",
        N_(lambda: npz(metadata=np.array(["[" * 100_000]))),
        r"JSON nested 100000 levels deep",
    ),
    Case(
        "metadata 2M characters",
        N_(lambda: npz(metadata=np.array(['{"a": "' + "x" * 2_000_000 + '"}']))),
        r"more than the limit of 1,048,576",
    ),
    Case(
        "metadata array",
        N_(lambda: npz(metadata=np.array(["[1, 2]"]))),
        r"metadata must be a JSON object, got list",
    ),
    Case(
        "metadata NaN",
        N_(lambda: npz(metadata=np.array(['{"a": NaN}']))),
        r"metadata: not valid JSON \(NaN is not a JSON number\)",
    ),
    Case(
        "metadata two strings",
        N_(lambda: npz(metadata=np.array(["{}", "{}"]))),
        r"metadata must be one JSON string",
    ),
    Case("metadata float", N_(lambda: npz(metadata=np.array([1.0]))), r"metadata must be one JSON string"),
    Case(
        "metadata bad code point",
        N_(lambda: npz(metadata=npy_raw(hdr("<U1", "(1,)"), struct.pack("<I", 0x110000)))),
        r"member 'metadata\.npy': str array holds 0x110000, not a Unicode code point",
    ),
    # ---- segment ids: dtypes and ranges, checked in their own dtype
    Case(
        "states float non-integral",
        N_(lambda: npz(first_states=BASE.first.states + 0.5)),
        r"first_states must be a 2-D integer array, got float64",
    ),
    Case(
        "states float integral",
        N_(lambda: npz(first_states=BASE.first.states.astype(float))),
        r"first_states must be a 2-D integer array, got float64",
    ),
    Case(
        "states float16",
        N_(lambda: npz(second_states=BASE.second.states.astype(np.float16))),
        r"second_states must be a 2-D integer array, got float16",
    ),
    Case(
        "states bool",
        N_(lambda: npz(first_states=BASE.first.states > 3)),
        r"first_states must be a 2-D integer array, got bool",
    ),
    Case(
        "states 1-D",
        N_(lambda: npz(first_states=BASE.first.states[:, 0])),
        r"first_states must be a 2-D integer array",
    ),
    Case(
        "states 3-D",
        N_(lambda: npz(first_states=BASE.first.states[:, :, None])),
        r"first_states must be a 2-D integer array",
    ),
    *[
        Case(
            f"states {dt} negative",
            N_(
                lambda dt=dt: npz(
                    first_states=np.where(np.arange(L + 1) == 2, -1, BASE.first.states).astype(dt)
                )
            ),
            r"first_states: expected integers in \[0, 9223372036854775807\], found -1 at index \(0, 2\)",
        )
        for dt in ("int8", "int16", "int32", "int64")
    ],
    Case(
        "states uint64 2**63+5",
        N_(lambda: npz(first_states=np.full((N, L + 1), BIG, dtype=U64))),
        r"first_states: expected integers in .*, found 9223372036854775813 at index \(0, 0\)",
    ),
    Case(
        "states uint64 max (wraps to -1)",
        N_(lambda: npz(second_states=np.full((N, L + 1), 2**64 - 1, dtype=U64))),
        r"found 18446744073709551615",
    ),
    Case(
        "actions uint64 2**63",
        N_(lambda: npz(second_actions=np.full((N, L), 2**63, dtype=U64))),
        r"second_actions: expected integers in .*, found 9223372036854775808",
    ),
    Case(
        "actions int8 -128",
        N_(lambda: npz(first_actions=np.full((N, L), -128, dtype=np.int8))),
        r"first_actions: expected integers in .*, found -128",
    ),
    # ---- shapes and labels
    Case(
        "actions do not match states",
        N_(lambda: npz(first_actions=BASE.first.states)),
        r"do not match \(N, L\+1\) and \(N, L\)",
    ),
    Case(
        "second has fewer pairs",
        N_(lambda: npz(second_states=BASE.second.states[:-1], second_actions=BASE.second.actions[:-1])),
        r"first has 20 segments but second has 19",
    ),
    Case(
        "labels length",
        N_(lambda: npz(labels=BASE.labels[:-1])),
        r"expected 20 labels \(one per pair\), got 19",
    ),
    Case(
        "labels NaN",
        N_(lambda: npz(labels=np.where(np.arange(N) == 3, np.nan, BASE.labels))),
        r"row 3 is nan",
    ),
    Case(
        "labels inf",
        N_(lambda: npz(labels=np.where(np.arange(N) == 0, np.inf, BASE.labels))),
        r"row 0 is inf",
    ),
    Case(
        "labels -0.5",
        N_(lambda: npz(labels=np.where(np.arange(N) == 1, -0.5, BASE.labels))),
        r"row 1 is -0\.5",
    ),
    Case(
        "labels 1.5", N_(lambda: npz(labels=np.where(np.arange(N) == 2, 1.5, BASE.labels))), r"row 2 is 1\.5"
    ),
    Case("labels big-endian NaN", N_(lambda: npz(labels=np.full(N, np.nan).astype(">f8"))), r"row 0 is nan"),
    Case("labels 2-D", N_(lambda: npz(labels=BASE.labels[:, None])), r"expected a 1-D array of labels"),
    Case(
        "labels str", N_(lambda: npz(labels=np.array(["1"] * N))), r"expected numeric labels, got dtype <U1"
    ),
    Case(
        "labels bool", N_(lambda: npz(labels=BASE.labels > 0.5)), r"expected numeric labels, got dtype bool"
    ),
    # ---- valid datasets the board refuses
    Case(
        "state uint32 max",
        N_(lambda: npz(first_states=np.full((N, L + 1), 2**32 - 1, dtype=np.uint32))),
        r"state index 4294967295 out of range for 100 states",
        load_ok=True,
    ),
    Case(
        "state 10**12",
        N_(lambda: npz(second_states=np.full((N, L + 1), 10**12))),
        r"state index 1000000000000 out of range",
        load_ok=True,
    ),
    Case(
        "action 7",
        N_(lambda: npz(first_actions=np.full((N, L), 7))),
        r"action index 7 out of range",
        load_ok=True,
    ),
    Case(
        "impossible transition",
        N_(lambda: npz(first_states=impossible_transition_states())),
        r"pair 0, first segment, step 0: transition .* is impossible on this board",
        load_ok=True,
    ),
    Case(
        "no pairs",
        N_(
            lambda: npz(
                first_states=np.zeros((0, L + 1), np.int64),
                first_actions=np.zeros((0, L), np.int64),
                second_states=np.zeros((0, L + 1), np.int64),
                second_actions=np.zeros((0, L), np.int64),
                labels=np.zeros(0),
            )
        ),
        r"has no preference pairs",
        load_ok=True,
    ),
    Case(
        "fewer pairs than folds",
        N_(
            lambda: npz(
                **{
                    k: np.asarray(v)[:1]
                    for k, v in base_arrays().items()
                    if k not in ("format_version", "metadata")
                }
            )
        ),
        r"has 1 pairs, fewer than --folds 2",
        load_ok=True,
    ),
    Case(
        "condition not a string",
        N_(lambda: npz(metadata=np.array(['{"condition": 5}']))),
        r"metadata 'condition' must be a non-empty string, got 5",
        load_ok=True,
    ),
    # ---- the published human format
    Case("human pairs empty", H_(pairs=b""), r"segment_pairs\.npy: empty file"),
    Case("human pairs text", H_(pairs=b"garbage that is not numpy"), r"segment_pairs\.npy: not a \.npy file"),
    Case(
        "human pairs is a zip",
        H_(pairs=zip_bytes([("a.npy", GOOD)])),
        r"segment_pairs\.npy: not a \.npy file \(it is a zip archive",
    ),
    Case(
        "human pairs pickled",
        H_(pairs=npy(np.array([None] * 4, dtype=object), allow_pickle=True)),
        r"segment_pairs\.npy: contains pickled objects",
    ),
    Case(
        "human pairs float",
        H_(pairs=human_pairs().astype(float)),
        r"expected integer cells and moves, got dtype float64",
    ),
    Case(
        "human pairs bool", H_(pairs=human_pairs() > 0), r"expected integer cells and moves, got dtype bool"
    ),
    Case("human pairs 3-D", H_(pairs=human_pairs()[:, 0]), r"expected shape \(N, 2, L\+1, 2\)"),
    Case(
        "human pairs 3 segments",
        H_(pairs=np.concatenate([human_pairs(), human_pairs()[:, :1]], axis=1)),
        r"expected shape \(N, 2, L\+1, 2\)",
    ),
    Case(
        "human cells uint64 2**63+5",
        H_(pairs=np.full((N, 2, L + 1, 2), BIG, dtype=U64)),
        r"cells and moves: expected integers in .*, found 9223372036854775813",
    ),
    # The moves' -1 stored as uint64 2**64 - 1: an int64 cast would turn them back into valid moves.
    Case(
        "human moves uint64 max (would wrap to -1, 'up')",
        H_(pairs=human_pairs().astype(U64)),
        r"found 18446744073709551615",
    ),
    Case(
        "human cell int8 -1",
        H_(pairs=with_pairs(lambda p: p.__setitem__((0, 0, 0), [-1, 3])).astype(np.int8)),
        r"start cell \(-1, 3\) of pair 0 \(segment 0\) is off the 10x10 board",
    ),
    Case(
        "human cell off board",
        H_(pairs=with_pairs(lambda p: p.__setitem__((1, 1, 0), [10, 2]))),
        r"start cell \(10, 2\) of pair 1 \(segment 1\) is off the 10x10 board",
    ),
    Case(
        "human start on a terminal",
        H_(pairs=with_pairs(lambda p: p.__setitem__((2, 0, 0), first_terminal_start_cell()))),
        r"of pair 2 \(segment 0\) is a terminal or house cell",
    ),
    Case(
        "human bad move",
        H_(pairs=with_pairs(lambda p: p.__setitem__((3, 0, 2), [2, 0]))),
        r"move 2 of pair 3 \(segment 0\) is \(2, 0\), not one of",
    ),
    Case(
        "human early padding",
        H_(pairs=with_pairs(lambda p: p.__setitem__((4, 1, 1), [0, 0]))),
        r"move 1 of pair 4 \(segment 1\) is \(0, 0\) padding but the segment has not entered",
    ),
    Case(
        "human pairs 2**37 claim",
        H_(pairs=npy_raw(hdr("<i8", f"({2**37}, 2, 4, 2)"))),
        r"segment_pairs\.npy: header declares .* more than the 536,870,912-byte limit",
    ),
    Case(
        "human pairs truncated",
        H_(pairs=npy(human_pairs())[:-20]),
        r"segment_pairs\.npy: truncated \.npy data \(the header declares 2,560 bytes, it holds 2,540\)",
    ),
    Case(
        "human pairs trailing data",
        H_(pairs=npy(human_pairs()) + b"\x00" * 8),
        r"segment_pairs\.npy: extra bytes after the \.npy data \(the header declares 2,560 bytes, it holds 2,568\)",
    ),
    Case(
        "human pairs header too long",
        H_(pairs=npy_raw("{" + " " * 70000 + "}", version=(2, 0))),
        r"\.npy header longer than the 10,000-byte limit",
    ),
    Case(
        "human pairs npy 3.0",
        H_(pairs=npy_raw(hdr("<i8", "(20, 2, 4, 2)"), version=(3, 0))),
        r"bad \.npy header \(format version 3\.0, expected 1\.0 or 2\.0\)",
    ),
    Case(
        "human pairs object header",
        H_(pairs=npy_raw(hdr("|O", "(20, 2, 4, 2)"))),
        r"contains pickled objects",
    ),
    Case(
        "human Y NaN",
        H_(y=np.where(np.arange(N) == 5, np.nan, human_y())),
        r"Y\.npy: labels must be finite probabilities in \[0, 1\]; row 5 is nan",
    ),
    Case("human Y 2-D", H_(y=human_y()[:, None]), r"Y\.npy: expected shape \(N,\) of labels"),
    Case("human Y length", H_(y=human_y()[:-1]), r"Y\.npy: has 19 labels but .* has 20 pairs"),
    Case(
        "human Y pickled",
        H_(y=npy(np.array([{"a": 1}] * N, dtype=object), allow_pickle=True)),
        r"Y\.npy: contains pickled objects",
    ),
    Case(
        "human Y 2**37 claim",
        H_(y=npy_raw(hdr("<f8", f"({2**37},)"))),
        r"Y\.npy: header declares .* limit of one array",
    ),
    Case("human Y out of range", H_(y=np.where(np.arange(N) == 0, 2.0, human_y())), r"row 0 is 2\.0"),
    Case("human Y bool", H_(y=human_y() > 0.5), r"expected numeric labels, got dtype bool"),
    Case("human Y complex", H_(y=human_y().astype(complex)), r"Y\.npy: dtype complex128 refused"),
    Case("human Y str", H_(y=np.array(["0.5"] * N)), r"expected numeric labels, got dtype <U3"),
    Case(
        "human Y missing",
        H_(drop_y=True),
        r"segment_pairs\.npy: has no matching segment_pairs/Y partner file",
    ),
    Case(
        "human no pairs",
        H_(pairs=human_pairs()[:0], y=human_y()[:0]),
        r"segment_pairs\.npy: contains no preference pairs",
    ),
]
IDS = [c.id for c in CASES]
assert len(set(IDS)) == len(IDS)
assert (human_pairs() < 0).any()  # the base data has -1 moves (the uint64 wrap case needs them)


def write_case(case: Case, folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for name, content in case.build().items():
        (folder / name).write_bytes(content)
    return folder


# --------------------------------------------------------------------------- the tests


def test_the_table_is_big_and_the_base_files_are_valid(tmp_path: Path) -> None:
    assert len(CASES) >= 70
    folder = tmp_path / "data"
    folder.mkdir()
    (folder / "x.npz").write_bytes(valid_npz())
    loaded = PreferenceDataset.load(folder / "x.npz")
    np.testing.assert_array_equal(loaded.first.states, BASE.first.states)
    np.testing.assert_array_equal(loaded.labels, BASE.labels)
    human = write_case(Case("valid human", H_(), ""), tmp_path / "human")
    ds = load_human_condition(human, CONDITION, MDP)
    np.testing.assert_array_equal(ds.first.states, BASE.first.states)
    np.testing.assert_array_equal(ds.labels, BASE.labels)


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_library_refuses(case: Case, tmp_path: Path) -> None:
    folder = write_case(case, tmp_path / "data")
    if case.human:
        from delivery_env.human import load_human_data

        with pytest.raises(ValueError, match=case.message) as info:
            load_human_data(folder, MDP)
        assert CONDITION in str(info.value)
        return
    path = folder / "x.npz"
    if case.load_ok:
        PreferenceDataset.load(path)  # a valid dataset: only the board can refuse it
        return
    with pytest.raises(ValueError, match=case.message) as info:
        PreferenceDataset.load(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_command_refuses_with_one_line(
    case: Case, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = write_case(case, tmp_path / "data")
    out = tmp_path / "out"
    rc = train.main(["likelihood", "--data", str(folder), "--out", str(out), "--folds", "2"])
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert rc == 2, captured.err
    assert len(lines) == 1 and lines[0].startswith("error: "), captured.err
    assert "Traceback" not in captured.err + captured.out
    assert ("x.npz" in lines[0]) or (CONDITION in lines[0]), lines[0]
    assert re.search(case.message, lines[0]), lines[0]
    assert not out.exists()  # refused before anything was written


SUBPROCESS_CASES = [
    "member without npy magic",
    "metadata 100,000 brackets",
    "states uint64 2**63+5",
    "deflate bomb (ratio)",
]


@pytest.mark.parametrize("name", SUBPROCESS_CASES)
def test_real_process_no_traceback_exit_2(name: str, tmp_path: Path) -> None:
    """Files that crashed before (or, the bomb, took 677 MB), through ``python train.py likelihood``."""
    case = CASES[IDS.index(name)]
    folder = write_case(case, tmp_path / "data")
    proc = subprocess.run(
        [
            sys.executable,
            str(REPO / "train.py"),
            "likelihood",
            "--data",
            str(folder),
            "--out",
            str(tmp_path / "o"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    assert "Traceback" not in proc.stderr


def test_deflate_bomb_is_refused_before_decompressing(tmp_path: Path) -> None:
    """A 64 MiB-of-zeros member compressed ~1000:1 is refused from the zip directory: the peak of
    Python-tracked memory while loading stays far below the member's size."""
    path = tmp_path / "bomb.npz"
    path.write_bytes(deflate_bomb(64 << 20))
    assert path.stat().st_size < 256 << 10  # the bomb is small on disk
    tracemalloc.start()
    try:
        with pytest.raises(ValueError, match="a zip bomb"):
            PreferenceDataset.load(path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 8 << 20, peak


def test_small_bombs_are_bounded_by_their_declared_size(tmp_path: Path) -> None:
    """Under the ratio floor a member may compress well, but is read only up to its declared size."""
    path = tmp_path / "small.npz"
    path.write_bytes(deflate_bomb(8 << 20, header_shape=(N,)))  # header: 20 labels, data: 8 MiB
    with pytest.raises(ValueError, match=r"member 'labels\.npy': extra bytes after the \.npy data"):
        PreferenceDataset.load(path)


def test_valid_variants_still_load(tmp_path: Path) -> None:
    """Byte order, Fortran order, small integer dtypes and compression are not hostile."""
    path = tmp_path / "v.npz"
    arrays = base_arrays()
    arrays["first_states"] = np.asfortranarray(BASE.first.states.astype(">i4"))
    arrays["second_actions"] = BASE.second.actions.astype(np.uint8)
    arrays["labels"] = BASE.labels.astype(">f8")
    np.savez_compressed(path, **arrays)  # type: ignore[arg-type]
    loaded = PreferenceDataset.load(path)
    np.testing.assert_array_equal(loaded.first.states, BASE.first.states)
    np.testing.assert_array_equal(loaded.second.actions, BASE.second.actions)
    np.testing.assert_array_equal(loaded.labels, BASE.labels)
    assert loaded.first.states.dtype == np.int64 and loaded.labels.dtype == np.float64
