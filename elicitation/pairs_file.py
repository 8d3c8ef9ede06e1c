"""Reading the segment pairs of a :class:`rlhf.datasets.PreferenceDataset` file that may be hostile.

``train.py elicit --pairs FILE`` shows the pairs of a file someone handed you. Everything in it is
checked before it costs memory or reaches numpy's general loader: the file must be a regular file of
bounded size and a plain zip archive (stored or deflated members, no encryption, no duplicate names);
each member the pairs need is read with its declared size bounded (a deflate bomb is refused before it
is inflated, and a member that inflates past its declared size fails its length/CRC check); each
``.npy`` header is parsed with ``numpy.lib.format``'s header readers (size-limited), and its dtype and
shape are checked — no object arrays (pickles), integer states and actions, the data exactly as long as
the header says — before a byte of data is read; integer ids are range-checked in their own dtype
(``uint64`` values ≥ 2**63 included) before any cast; the metadata JSON is bounded in size and depth.
Any problem is one ``ValueError`` naming the file and what is wrong.
"""

from __future__ import annotations

import os
import stat
import zipfile
import zlib
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.lib import format as npy_format
from numpy.typing import NDArray

from elicitation.bounded_json import loads_bounded
from rlhf.segments import Segments

MAX_FILE_BYTES = 256 * 2**20
"""Largest pairs file accepted."""
MAX_MEMBER_BYTES = 128 * 2**20
"""Largest uncompressed member (one array) accepted."""
MAX_TOTAL_BYTES = 256 * 2**20
"""Largest uncompressed size of the members read, together."""
MAX_METADATA_BYTES = 16 * 2**20
"""Largest ``metadata`` member (its JSON is UTF-32 in the ``.npy``, 4 bytes a character)."""
MAX_METADATA_DEPTH = 64
MAX_HEADER_BYTES = 10_000
MAX_MEMBERS = 64
FORMAT_VERSION = 1

_SEGMENT_KEYS = ("first_states", "first_actions", "second_states", "second_actions")
_KEYS = ("format_version", *_SEGMENT_KEYS, "labels", "metadata")


def _fail(path: Path, message: str) -> ValueError:
    return ValueError(f"{path}: {message}")


def _open_regular(path: Path) -> IO[bytes]:
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such pairs file") from None
    except OSError as e:
        raise _fail(path, f"cannot be read ({e.strerror or e})") from None
    if stat.S_ISDIR(st.st_mode):
        raise _fail(path, "is a directory, expected a preference-dataset .npz file")
    if not stat.S_ISREG(st.st_mode):
        raise _fail(
            path, "is not a regular file (a pipe or a device?), expected a preference-dataset .npz file"
        )
    if st.st_size > MAX_FILE_BYTES:
        raise _fail(path, f"is {st.st_size} bytes, more than the {MAX_FILE_BYTES} accepted for a pairs file")
    try:
        f = open(path, "rb")  # closed by the caller
    except OSError as e:
        raise _fail(path, f"cannot be read ({e.strerror or e})") from None
    magic = f.read(4)
    f.seek(0)
    if magic != b"PK\x03\x04":
        f.close()
        what = (
            "empty file" if not magic else "a single .npy array" if magic == b"\x93NUM" else "unknown content"
        )
        raise _fail(path, f"not an .npz archive ({what}); expected a file written by PreferenceDataset.save")
    return f


def _read_npy(path: Path, zf: zipfile.ZipFile, info: zipfile.ZipInfo, key: str) -> NDArray[Any]:
    """One member as an array, after its header and declared size are checked."""
    where = f"member {info.filename!r}"
    with zf.open(info) as fp:
        try:
            version = npy_format.read_magic(fp)
        except (ValueError, EOFError) as e:
            raise _fail(path, f"{where} is not an .npy array (no .npy header: {e})") from None
        try:
            if version == (1, 0):
                shape, fortran, dtype = npy_format.read_array_header_1_0(fp, max_header_size=MAX_HEADER_BYTES)
            elif version == (2, 0):
                shape, fortran, dtype = npy_format.read_array_header_2_0(fp, max_header_size=MAX_HEADER_BYTES)
            else:
                raise ValueError(f".npy format version {version[0]}.{version[1]} is not read here (1.0, 2.0)")
        except (ValueError, SyntaxError, TypeError, RecursionError, MemoryError, EOFError) as e:
            msg = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise _fail(path, f"{where} has a bad .npy header ({msg[:200]})") from None
        dtype = np.dtype(dtype)
        if dtype.hasobject:
            raise _fail(path, f"{where} holds Python objects (a pickle), which are refused")
        if dtype.fields is not None or dtype.subdtype is not None:
            raise _fail(path, f"{where} has a structured dtype {dtype}, expected plain numbers")
        if not all(isinstance(d, int) and d >= 0 for d in shape):
            raise _fail(path, f"{where} has a bad shape {shape!r}")
        count = 1
        for d in shape:
            count *= d
        nbytes = count * dtype.itemsize
        if nbytes > info.file_size:
            raise _fail(
                path,
                f"{where}: its header announces {dtype} {shape} ({nbytes} bytes), more than the member's "
                f"{info.file_size} bytes",
            )
        try:
            data = fp.read(nbytes)
            trailing = fp.read(1)
        except (zipfile.BadZipFile, zlib.error, EOFError, OSError) as e:
            raise _fail(path, f"{where} is corrupt ({type(e).__name__}: {e})") from None
        if len(data) != nbytes or trailing:
            raise _fail(
                path,
                f"{where}: holds {len(data) + len(trailing)}+ bytes of data, its header announces {nbytes}",
            )
    arr = np.frombuffer(data, dtype=dtype)
    return arr.reshape(shape, order="F" if fortran else "C")


def _read_members(path: Path, f: IO[bytes]) -> dict[str, NDArray[Any]]:
    try:
        zf = zipfile.ZipFile(f)
    except (
        zipfile.BadZipFile,
        zipfile.LargeZipFile,
        NotImplementedError,
        ValueError,
        EOFError,
        OSError,
    ) as e:
        raise _fail(path, f"corrupt or truncated .npz file ({type(e).__name__}: {e})") from None
    with zf:
        infos = zf.infolist()
        if len(infos) > MAX_MEMBERS:
            raise _fail(path, f"has {len(infos)} members, more than a preference dataset's {len(_KEYS)}")
        names = [i.filename for i in infos]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise _fail(path, f"has several members named {dupes[0]!r} (a tampered archive)")
        by_key = {i.filename.removesuffix(".npy"): i for i in infos}
        missing = [k for k in _KEYS if k not in by_key]
        if missing:
            raise _fail(path, f"not a preference dataset, missing keys {missing}")
        total = 0
        out: dict[str, NDArray[Any]] = {}
        for key in _KEYS:
            info = by_key[key]
            limit = MAX_METADATA_BYTES if key == "metadata" else MAX_MEMBER_BYTES
            if info.flag_bits & 0x1:
                raise _fail(path, f"member {info.filename!r} is encrypted")
            if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
                raise _fail(
                    path,
                    f"member {info.filename!r} uses compression method {info.compress_type}, expected stored or deflated",
                )
            if info.file_size > limit:
                raise _fail(
                    path,
                    f"member {info.filename!r} inflates to {info.file_size} bytes, more than the {limit} accepted",
                )
            total += info.file_size
            if total > MAX_TOTAL_BYTES:
                raise _fail(path, f"its members inflate to more than {MAX_TOTAL_BYTES} bytes")
            try:
                out[key] = _read_npy(path, zf, info, key)
            except (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError, RuntimeError) as e:
                raise _fail(path, f"member {info.filename!r} is corrupt ({type(e).__name__}: {e})") from None
        return out


def _check_ids(path: Path, key: str, arr: NDArray[Any], upper: int, what: str) -> NDArray[np.int64]:
    if arr.ndim != 2 or arr.dtype.kind not in "iu":
        raise _fail(path, f"{key} must be a 2-D integer array, got {arr.dtype} {arr.shape}")
    # Compared in the array's own dtype (numpy compares with Python ints exactly), so uint64 ids of
    # 2**63 and more are caught before the cast to int64 would wrap them to negatives.
    bad = np.argwhere((arr < 0) | (arr >= upper))
    if bad.size:
        row, col = (int(v) for v in bad[0])
        raise _fail(
            path, f"{key}: {what} {arr[row, col]} in pair {row} is out of range, expected 0..{upper - 1}"
        )
    return arr.astype(np.int64)


def read_pair_segments(
    path: str | os.PathLike[str], n_states: int, n_actions: int
) -> tuple[Segments, Segments]:
    """The ``(first, second)`` segments of a preference-dataset file, checked as described above.

    Args:
        path: the ``.npz`` file (labels are read but not used).
        n_states: states of the board the pairs are for (ids must be ``0 … n_states − 1``).
        n_actions: actions of that board.

    Raises:
        ValueError: one line naming the file and the problem.
        FileNotFoundError: the file does not exist.
    """
    p = Path(path)
    with _open_regular(p) as f:
        arrays = _read_members(p, f)
    version = arrays["format_version"]
    if version.shape != () or version.dtype.kind not in "iu":
        raise _fail(p, f"format_version must be an integer scalar, got {version.dtype} {version.shape}")
    if int(version) != FORMAT_VERSION:
        raise _fail(p, f"unsupported format_version {int(version)} (this version reads {FORMAT_VERSION})")
    meta = arrays["metadata"]
    if meta.shape != (1,) or meta.dtype.kind != "U":
        raise _fail(p, f"metadata must be one JSON string, got {meta.dtype} {meta.shape}")
    try:
        metadata = loads_bounded(str(meta[0]), max_depth=MAX_METADATA_DEPTH, max_bytes=MAX_METADATA_BYTES)
    except ValueError as e:
        raise _fail(p, f"metadata: {e}") from None
    if not isinstance(metadata, dict):
        raise _fail(p, f"metadata must be a JSON object, got {type(metadata).__name__}")
    segs = {}
    for key in _SEGMENT_KEYS:
        upper, what = (n_states, "state") if key.endswith("states") else (n_actions, "action")
        segs[key] = _check_ids(p, key, arrays[key], upper, what)
    n = segs["first_states"].shape[0]
    labels = arrays["labels"]
    if labels.shape != (n,) or labels.dtype.kind not in "fiub":
        raise _fail(p, f"labels must be {n} numbers, got {labels.dtype} {labels.shape}")
    try:
        first = Segments(segs["first_states"], segs["first_actions"])
        second = Segments(segs["second_states"], segs["second_actions"])
    except ValueError as e:
        raise _fail(p, str(e)) from None
    if len(first) != len(second) or first.length != second.length:
        raise _fail(
            p,
            f"first {first.states.shape} and second {second.states.shape} must hold the same number of "
            "segments of the same length",
        )
    return first, second
