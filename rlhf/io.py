"""Files on disk: atomic writes (a temporary file beside the target, then rename) and safe reads of
``.npy``/``.npz``/JSON files from others (bounded, no pickles, one ``ValueError`` per problem).

The JSON readers live in :mod:`rlhf.safe_json` and are re-exported here: read files through this module.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import stat
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, Iterator

import numpy as np
from numpy.typing import NDArray

from rlhf.safe_json import MAX_JSON_CHARS, MAX_JSON_DEPTH, json_depth, loads_json, read_json

if TYPE_CHECKING:
    import zipfile

__all__ = [
    "ALLOWED_KINDS",
    "DEFAULT_LIMITS",
    "MAX_JSON_CHARS",
    "MAX_JSON_DEPTH",
    "ReadLimits",
    "atomic_open",
    "check_int_range",
    "first_out_of_range",
    "json_default",
    "json_depth",
    "loads_json",
    "read_json",
    "read_npy",
    "read_npz",
    "write_json",
    "write_npz",
]


def _umask() -> int:
    """The process umask, read without changing it (Linux ``/proc``); 0o022 where unavailable."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    return 0o022


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str = "w") -> Iterator[IO[Any]]:
    """Open a temporary file beside ``path``; on success rename it onto ``path``, else delete it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        # mkstemp makes the file owner-only (0600); give it the mode open(path, "w") would (best
        # effort: a file system without permissions must not make the write fail).
        with contextlib.suppress(OSError):
            os.chmod(tmp, 0o666 & ~_umask())
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json(path: str | os.PathLike[str], data: Any) -> None:
    """Write ``data`` as indented JSON, atomically."""
    with atomic_open(path, "w") as f:
        json.dump(data, f, indent=2, sort_keys=False, default=json_default)
        f.write("\n")


def write_npz(path: str | os.PathLike[str], **arrays: Any) -> None:
    """Write arrays to an ``.npz`` file, atomically (no pickled objects allowed)."""
    for name, value in arrays.items():
        if np.asarray(value).dtype == object:
            raise TypeError(f"write_npz: array {name!r} has dtype object; only plain arrays are stored")
    with atomic_open(path, "wb") as f:
        np.savez(f, **arrays)


def json_default(obj: Any) -> Any:
    """The ``default=`` of :func:`json.dump` used by :func:`write_json`: numpy scalars and arrays as
    Python numbers and lists, paths as strings; anything else is a ``TypeError``."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot write {type(obj).__name__} as JSON")


# --------------------------------------------------------------------------- safe reading
#
# Files from others (shared datasets, uploads, a colleague's run) are read as hostile: every check
# happens before memory is committed, so a crafted file costs at most the bounds below, and every
# failure is one ``ValueError`` naming the file, the member and what was expected.

_NPY_MAGIC = b"\x93NUMPY"
_ZIP_MAGIC = b"PK\x03\x04"
_EMPTY_ZIP_MAGIC = b"PK\x05\x06"
_CHUNK = 1 << 20

ALLOWED_KINDS: frozenset[str] = frozenset("biufU")
"""Array kinds a reader accepts by default: bool, signed and unsigned integers, floats, unicode."""

_KIND_ORDER = "biufcmMSUV"
_KIND_NAMES = {
    "b": "bool",
    "i": "signed integer",
    "u": "unsigned integer",
    "f": "float",
    "c": "complex",
    "m": "timedelta",
    "M": "datetime",
    "S": "bytes",
    "U": "str",
    "V": "void",
}


@dataclass(frozen=True)
class ReadLimits:
    """Bounds of :func:`read_npz` / :func:`read_npy`, checked before any data is read.

    The defaults fit datasets of millions of preference pairs and refuse anything that would need
    more memory than a laptop has to spare.
    """

    max_array_bytes: int = 512 << 20
    """Largest data of one array (shape × itemsize), in bytes."""
    max_total_bytes: int = 1 << 30
    """Largest data of all arrays of one file together."""
    max_header_bytes: int = 10_000
    """Largest ``.npy`` header (numpy's own default bound)."""
    max_members: int = 64
    """Most members of one ``.npz`` archive."""
    max_ratio: int = 200
    """Largest compression ratio (uncompressed / compressed size) of a member larger than
    ``ratio_floor``: a deflate bomb is refused from the zip directory, before decompressing."""
    ratio_floor: int = 16 << 20
    """Members up to this uncompressed size are exempt from ``max_ratio`` (small either way)."""
    max_file_bytes: int | None = None
    """Largest file on disk; ``None``: no bound of its own (the bounds above limit what is read)."""

    def __post_init__(self) -> None:
        for name in ("max_array_bytes", "max_total_bytes", "max_header_bytes", "max_members", "max_ratio"):
            _check_positive(name, getattr(self, name))
        if self.max_file_bytes is not None:
            _check_positive("max_file_bytes", self.max_file_bytes)


def _check_positive(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"ReadLimits.{name}: expected a positive integer, got {value!r}")


DEFAULT_LIMITS = ReadLimits()


def _describe_kinds(kinds: frozenset[str]) -> str:
    return ", ".join(_KIND_NAMES.get(k, k) for k in sorted(kinds, key=_KIND_ORDER.find))


def _check_dtype(dtype: np.dtype, where: str, kinds: frozenset[str]) -> None:
    if dtype.hasobject:
        raise ValueError(f"{where}: contains pickled objects, which are refused (allow_pickle=False)")
    expected = f"expected a plain {_describe_kinds(kinds)} array"
    if dtype.fields is not None or dtype.subdtype is not None:
        raise ValueError(f"{where}: structured dtype {dtype} refused; {expected}")
    if dtype.kind not in kinds:
        raise ValueError(f"{where}: dtype {dtype} refused; {expected}")
    if dtype.itemsize == 0:
        raise ValueError(f"{where}: zero-size dtype {dtype} refused; {expected}")


def _bad_header(where: str, text: str) -> ValueError:
    return ValueError(f"{where}: bad .npy header ({text})")


def _truncated_header(where: str) -> ValueError:
    return ValueError(f"{where}: truncated .npy file (it ends before its header is complete)")


def _read_header(f: IO[bytes], where: str, limits: ReadLimits) -> tuple[tuple[int, ...], bool, np.dtype]:
    """Parse a ``.npy`` header with numpy's public API; return ``(shape, fortran_order, dtype)``."""
    from numpy.lib import format as npy

    magic = f.read(len(_NPY_MAGIC))
    if magic != _NPY_MAGIC:
        if _NPY_MAGIC.startswith(magic):
            raise _truncated_header(where)
        raise ValueError(
            f"{where}: not a .npy file (expected the magic {_NPY_MAGIC!r}, it starts with {magic!r})"
        )
    version = f.read(2)
    if len(version) != 2:
        raise _truncated_header(where)
    readers = {(1, 0): npy.read_array_header_1_0, (2, 0): npy.read_array_header_2_0}
    if (version[0], version[1]) not in readers:
        raise _bad_header(where, f"format version {version[0]}.{version[1]}, expected 1.0 or 2.0")
    try:
        shape, fortran, dtype = readers[version[0], version[1]](f, max_header_size=limits.max_header_bytes)
    except ValueError as e:
        text = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        if "max_header_size" in text or "Header info length" in text:
            raise ValueError(
                f"{where}: .npy header longer than the {limits.max_header_bytes:,}-byte limit"
            ) from None
        if text.startswith("EOF"):
            raise _truncated_header(where) from None
        raise _bad_header(where, text[:200]) from None
    except (SyntaxError, TypeError, MemoryError, RecursionError, OverflowError) as e:
        raise _bad_header(where, f"unparsable: {type(e).__name__}") from None
    return tuple(int(n) for n in shape), bool(fortran), np.dtype(dtype)


def _read_array(
    f: IO[bytes], where: str, limits: ReadLimits, kinds: frozenset[str], available: int, budget: list[int]
) -> NDArray[Any]:
    """Read one ``.npy`` stream holding ``available`` bytes in all (header included), within ``budget``.

    The header is checked in this order: its dtype; the size of its data against the limit of one
    array (where that limit is tighter than the file's); against the bytes the stream holds; against
    what is left of the file's budget. Nothing is allocated before all of them pass.
    """
    start = f.tell()
    shape, fortran, dtype = _read_header(f, where, limits)
    held = available - (f.tell() - start)
    _check_dtype(dtype, where, kinds)
    nbytes = _check_data_size(where, shape, dtype, limits, held, budget[0])
    budget[0] -= nbytes
    flat = _read_data(f, where, math.prod(shape), dtype, nbytes)
    return _native(flat, where).reshape(shape, order="F" if fortran else "C")


def _check_data_size(
    where: str, shape: tuple[int, ...], dtype: np.dtype[Any], limits: ReadLimits, held: int, left: int
) -> int:
    """The data size the header declares, checked against the limits, the ``held`` bytes and ``left``."""
    if any(n < 0 for n in shape):
        raise _bad_header(where, f"negative dimension in shape {shape}")
    nbytes = math.prod(shape) * dtype.itemsize
    declared = f"header declares shape {shape} of {dtype} ({nbytes:,} bytes)"
    if nbytes > limits.max_array_bytes and limits.max_array_bytes < limits.max_total_bytes:
        raise ValueError(
            f"{where}: {declared}, more than the {limits.max_array_bytes:,}-byte limit of one array"
        )
    if nbytes != held:
        problem = "truncated .npy data" if nbytes > held else "extra bytes after the .npy data"
        raise _data_error(where, problem, nbytes, f"it holds {held:,}")
    if nbytes > left:
        raise ValueError(
            f"{where}: {declared}, more than the {left:,} bytes left of the "
            f"{limits.max_total_bytes:,}-byte limit of all arrays together"
        )
    return nbytes


def _read_data(f: IO[bytes], where: str, count: int, dtype: np.dtype[Any], nbytes: int) -> NDArray[Any]:
    """Exactly ``nbytes`` from ``f`` into a flat array of ``count`` items, in chunks; nothing may follow."""
    flat = np.empty(count, dtype=dtype)
    raw = flat.view(np.uint8).data if count else memoryview(b"")
    pos = 0
    while pos < nbytes:
        got = f.readinto(raw[pos : pos + _CHUNK])  # type: ignore[attr-defined]
        if not got:
            raise _data_error(where, "truncated .npy data", nbytes, f"it ends after {pos:,}")
        pos += got
    if f.read(1):
        raise _data_error(where, "extra bytes after the .npy data", nbytes, "more follow")
    return flat


def _native(flat: NDArray[Any], where: str) -> NDArray[Any]:
    """Booleans from any nonzero byte (as numpy's own casts read them), native byte order, valid str."""
    dtype = flat.dtype
    if dtype.kind == "b":
        return np.asarray(flat.view(np.uint8) != 0)
    if not dtype.isnative:
        flat = flat.astype(dtype.newbyteorder("="))
    if dtype.kind == "U" and flat.size and int(flat.view(np.uint32).max()) > 0x10FFFF:
        # Not a code point: str() of it would fail inside CPython.
        raise ValueError(
            f"{where}: str array holds {int(flat.view(np.uint32).max()):#x}, not a Unicode code point "
            "(expected at most 0x10ffff)"
        )
    return flat


def _data_error(where: str, problem: str, nbytes: int, found: str) -> ValueError:
    return ValueError(f"{where}: {problem} (the header declares {nbytes:,} bytes, {found})")


def _open_regular(path: Path, expected: str, limits: ReadLimits) -> tuple[IO[bytes], int]:
    """Open ``path`` if it is a non-empty regular file within ``limits.max_file_bytes``; return the file
    and its size. The checks are made on the open descriptor (a path swapped in between is not read)
    and the open does not wait (a named pipe with no writer is refused, not waited on)."""
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_BINARY", 0)
    try:
        fd = os.open(path, flags)
    except FileNotFoundError:
        raise ValueError(f"{path}: file not found") from None
    except OSError as e:
        raise ValueError(f"{path}: cannot read ({e.strerror or e})") from None
    try:
        st = os.fstat(fd)
        if stat.S_ISDIR(st.st_mode):
            raise ValueError(f"{path}: is a directory, expected {expected}")
        if not stat.S_ISREG(st.st_mode):
            raise ValueError(f"{path}: not a regular file (a pipe or a device?), expected {expected}")
        if st.st_size == 0:
            raise ValueError(f"{path}: empty file, expected {expected}")
        if limits.max_file_bytes is not None and st.st_size > limits.max_file_bytes:
            raise ValueError(
                f"{path}: {st.st_size:,} bytes on disk, more than the {limits.max_file_bytes:,}-byte limit "
                "of one file"
            )
        return os.fdopen(fd, "rb"), st.st_size
    except BaseException:
        os.close(fd)
        raise


def read_npy(
    path: str | os.PathLike[str],
    *,
    limits: ReadLimits = DEFAULT_LIMITS,
    kinds: frozenset[str] = ALLOWED_KINDS,
) -> NDArray[Any]:
    """Read one ``.npy`` file safely: a regular file (not a directory, pipe or device), no pickles, a
    parsed and bounded header, only ``kinds`` dtypes, shape × itemsize checked against ``limits`` and
    against the file size before reading.

    Raises:
        ValueError: naming the file and what was expected (missing, not a regular file, empty, too
            large, not ``.npy``, a bad or too long header, a refused dtype, truncated, extra data).
    """
    path = Path(path)
    f, size = _open_regular(path, "a .npy array", limits)
    try:
        with f:
            if f.read(4) in (_ZIP_MAGIC, _EMPTY_ZIP_MAGIC):
                raise ValueError(f"{path}: not a .npy file (it is a zip archive, e.g. an .npz)")
            f.seek(0)
            return _read_array(f, str(path), limits, kinds, size, [limits.max_total_bytes])
    except OSError as e:
        raise ValueError(f"{path}: cannot read ({e.strerror or e})") from None


def read_npz(
    path: str | os.PathLike[str],
    *,
    limits: ReadLimits = DEFAULT_LIMITS,
    kinds: frozenset[str] = ALLOWED_KINDS,
) -> dict[str, NDArray[Any]]:
    """All arrays of an ``.npz`` archive, read safely: the archive must be a regular file (not a
    directory, pipe or device) within ``limits.max_file_bytes``; every member must be a real ``.npy``
    (checked as :func:`read_npy`), stored or deflated, not encrypted, unique; declared sizes and
    compression ratios are checked from the zip directory before decompressing, and decompression
    stops at the declared size.

    Args:
        kinds: the dtype kinds accepted (:data:`ALLOWED_KINDS` by default); a caller whose own checks
            name the key of a wrong dtype may pass more (objects and structured dtypes are always
            refused).

    Returns:
        ``{key: array}`` with keys as :func:`numpy.savez` names them (member name without ``.npy``).

    Raises:
        ValueError: naming the file, the member and what was expected.
    """
    import zipfile
    import zlib

    path = Path(path)
    f, _ = _open_regular(path, "an .npz archive", limits)
    with f:
        try:
            magic = f.read(4)
            f.seek(0)
        except OSError as e:
            raise ValueError(f"{path}: cannot read ({e.strerror or e})") from None
        if magic == _NPY_MAGIC[:4]:
            raise ValueError(f"{path}: not an .npz archive (it is a single .npy array)")
        if magic not in (_ZIP_MAGIC, _EMPTY_ZIP_MAGIC):
            raise ValueError(
                f"{path}: not an .npz archive (expected a zip archive, it starts with {magic!r})"
            )
        try:
            zf = zipfile.ZipFile(f)
        except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError, NotImplementedError) as e:
            raise ValueError(f"{path}: corrupt or truncated .npz file ({type(e).__name__}: {e})") from None
        with zf:
            return _read_members(zf, path, limits, kinds)


def _read_members(
    zf: zipfile.ZipFile, path: Path, limits: ReadLimits, kinds: frozenset[str]
) -> dict[str, NDArray[Any]]:
    infos = zf.infolist()
    if len(infos) > limits.max_members:
        raise ValueError(f"{path}: {len(infos)} members, more than the limit of {limits.max_members:,}")
    seen: set[str] = set()
    declared = 0
    for info in infos:
        where = f"{path}: member {info.filename!r}"
        _check_member_kind(info, where, seen)
        declared += info.file_size
        _check_member_size(info, where, limits, declared, len(infos))
    budget = [limits.max_total_bytes]
    return {
        info.filename[: -len(".npy")]: _read_member(
            zf, info, f"{path}: member {info.filename!r}", limits, kinds, budget
        )
        for info in infos
    }


def _check_member_kind(info: zipfile.ZipInfo, where: str, seen: set[str]) -> None:
    """A plain (stored or deflated, not encrypted) ``<key>.npy`` member whose key is not in ``seen``."""
    import zipfile

    if info.is_dir() or not info.filename.endswith(".npy"):
        raise ValueError(f"{where}: not a .npy member (expected only members named <key>.npy)")
    if info.flag_bits & 0x1:
        raise ValueError(f"{where}: encrypted member refused (expected plain zip members)")
    if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
        raise ValueError(
            f"{where}: compression method {info.compress_type} refused (expected stored or deflated)"
        )
    key = info.filename[: -len(".npy")]
    if key in seen:
        raise ValueError(f"{where}: appears more than once (expected each member name once)")
    seen.add(key)


def _check_member_size(info: zipfile.ZipInfo, where: str, limits: ReadLimits, declared: int, n: int) -> None:
    """The sizes the zip directory declares (this member's, ``declared`` for the members up to it, of
    ``n``) and the member's compression ratio, against ``limits``."""
    import zipfile

    if info.file_size > limits.max_array_bytes + limits.max_header_bytes + 16:
        raise ValueError(
            f"{where}: the zip directory declares {info.file_size:,} bytes uncompressed, more than "
            f"the {limits.max_array_bytes:,}-byte limit of one array"
        )
    if declared > limits.max_total_bytes + n * (limits.max_header_bytes + 16):
        raise ValueError(
            f"{where}: the zip directory declares {declared:,} bytes uncompressed for the members up to "
            f"this one, more than the {limits.max_total_bytes:,}-byte limit of all arrays together"
        )
    packed = max(info.compress_size, 1)
    if (
        info.compress_type == zipfile.ZIP_DEFLATED
        and info.file_size > limits.ratio_floor
        and info.file_size > limits.max_ratio * packed
    ):
        raise ValueError(
            f"{where}: compression ratio {info.file_size / packed:,.0f}:1 ({info.file_size:,} bytes from "
            f"{info.compress_size:,}) is above the limit of {limits.max_ratio}:1 (a zip bomb?)"
        )


def _read_member(
    zf: zipfile.ZipFile,
    info: zipfile.ZipInfo,
    where: str,
    limits: ReadLimits,
    kinds: frozenset[str],
    budget: list[int],
) -> NDArray[Any]:
    import zipfile
    import zlib

    try:
        with zf.open(info) as member:  # not seekable: _CountingReader gives the position
            stream: Any = _CountingReader(member)
            return _read_array(stream, where, limits, kinds, info.file_size, budget)
    except ValueError:
        raise
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, RuntimeError, NotImplementedError) as e:
        raise ValueError(f"{where}: corrupt or truncated member ({type(e).__name__}: {e})") from None


class _CountingReader:
    """A read-only stream over ``raw`` that counts the bytes read (and so knows its position)."""

    def __init__(self, raw: IO[bytes]) -> None:
        self.raw, self.count = raw, 0

    def read(self, n: int = -1) -> bytes:
        data = self.raw.read(n)
        self.count += len(data)
        return data

    def readinto(self, buf: memoryview) -> int:
        data = self.raw.read(len(buf))
        buf[: len(data)] = data
        self.count += len(data)
        return len(data)

    def tell(self) -> int:
        return self.count

    def seekable(self) -> bool:
        return True


# --------------------------------------------------------------------------- checks of read values


def first_out_of_range(arr: NDArray[Any], low: int, high: int) -> tuple[int, ...] | None:
    """The index of the first element of the integer array ``arr`` outside ``[low, high]``, or ``None``.

    Compared exactly in the array's own dtype (no cast: uint64 values ≥ 2**63 and bounds beyond the
    dtype's range are handled as the integers they are).
    """
    arr = np.asarray(arr)
    if arr.dtype.kind not in "iu":
        raise TypeError(f"first_out_of_range: expected an integer array, got dtype {arr.dtype}")
    low, high = int(low), int(high)
    if not arr.size or (low <= int(arr.min()) and int(arr.max()) <= high):  # exact, in the own dtype
        return None
    info = np.iinfo(arr.dtype)
    bad = np.zeros(arr.shape, dtype=bool)
    if low > info.max or high < info.min:
        bad[...] = True
    else:
        if low > info.min:
            bad |= arr < arr.dtype.type(low)
        if high < info.max:
            bad |= arr > arr.dtype.type(high)
    return tuple(int(i) for i in np.argwhere(bad)[0])


def check_int_range(arr: NDArray[Any], where: str, low: int, high: int) -> NDArray[np.int64]:
    """Check that ``arr`` holds integers in ``[low, high]`` — compared in the array's own dtype, before
    any cast (:func:`first_out_of_range`) — and return them as int64.

    Any integer dtype (int8 … uint64) is accepted; bool and float arrays are refused (ids are
    integers), as are values that an int64 cast would wrap (uint64 ≥ 2**63).

    Raises:
        ValueError: naming ``where``, the first offending index and its value.
    """
    arr = np.asarray(arr)
    if arr.dtype.kind not in "iu":
        raise ValueError(f"{where}: expected integers, got dtype {arr.dtype}")
    low, high = int(low), min(int(high), int(np.iinfo(np.int64).max))
    idx = first_out_of_range(arr, low, high)
    if idx is not None:
        at = idx[0] if len(idx) == 1 else idx
        raise ValueError(
            f"{where}: expected integers in [{low}, {high}], found {int(arr[idx])} at index {at}"
        )
    return arr.astype(np.int64)
