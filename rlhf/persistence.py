"""One save format for everything ``rlhf`` saves: a folder with ``config.json`` and arrays.

Learners, policy sets, tabular policies and Q-learning models are saved the same way::

    path/
      config.json     {"class": ..., "format_version": ..., ...}  (what the object is, its settings)
      arrays.npz      plain arrays (no pickles; read with allow_pickle=False), if any
      model.pt        a torch state_dict (read with weights_only=True), for torch modules
      <child>/        a saved part of the object, in this same format (e.g. a learner's policy set)

The folder is written beside its target under a temporary name and renamed into place, so a reader
never sees half a save; an earlier save at ``path`` is replaced, any other non-empty folder is refused.
Reading a missing, corrupt or hostile file raises ``ValueError`` with one line naming the file and
what is wrong — never a pickle, zip or torch error.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
import warnings
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from numpy.typing import NDArray

from rlhf.io import atomic_open, read_json, read_npz, write_json, write_npz

if TYPE_CHECKING:
    import gymnasium as gym
    import torch

__all__ = [
    "ARRAYS_FILE",
    "CONFIG_FILE",
    "STATE_FILE",
    "atomic_folder",
    "read_arrays",
    "read_config",
    "read_state_dict",
    "space_config",
    "space_from_config",
    "write_folder",
]

CONFIG_FILE = "config.json"
ARRAYS_FILE = "arrays.npz"
STATE_FILE = "model.pt"


@contextlib.contextmanager
def atomic_folder(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield an empty temporary folder beside ``path``; on success it replaces ``path``.

    Raises:
        ValueError: if ``path`` is a file, or a non-empty folder that is not an earlier save (no
            ``config.json``): saving never deletes what it did not write.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{path}: exists and is not a folder")
    if path.is_dir() and any(path.iterdir()) and not (path / CONFIG_FILE).is_file():
        raise ValueError(
            f"{path}: a non-empty folder that holds no saved object ({CONFIG_FILE}); choose another"
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.{secrets.token_hex(4)}.tmp"
    tmp.mkdir()
    try:
        yield tmp
        if path.exists():
            old = path.parent / f".{path.name}.{secrets.token_hex(4)}.old"
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_folder(
    folder: Path,
    config: Mapping[str, Any],
    arrays: Mapping[str, NDArray[Any]] | None = None,
    state_dict: Mapping[str, torch.Tensor] | None = None,
) -> None:
    """Write ``config.json`` (last), ``arrays.npz`` and ``model.pt`` into ``folder`` (e.g. an :func:`atomic_folder`)."""
    if arrays:
        write_npz(folder / ARRAYS_FILE, **dict(arrays))
    if state_dict is not None:
        import torch

        with atomic_open(folder / STATE_FILE, "wb") as f:
            torch.save({k: v.detach().cpu() for k, v in state_dict.items()}, f)
    write_json(folder / CONFIG_FILE, dict(config))


def read_config(
    path: str | os.PathLike[str], kind: str | Sequence[str], format_version: int
) -> dict[str, Any]:
    """Read ``path/config.json`` (bounded, :func:`rlhf.io.read_json`) and check its ``class`` (one of
    ``kind``) and ``format_version``.

    Raises:
        ValueError: the file is missing, too large or deep, not a JSON object, or of another class / version.
    """
    file = Path(path) / CONFIG_FILE
    kinds = (kind,) if isinstance(kind, str) else tuple(kind)
    if not file.is_file():
        raise ValueError(f"{file}: cannot read the saved config (no such file)")
    config = read_json(file)
    if not isinstance(config, dict):
        raise ValueError(f"{file}: expected a JSON object, got {type(config).__name__}")
    if config.get("class") not in kinds:
        raise ValueError(f"{file}: holds a {config.get('class')!r}, expected {' or '.join(kinds)}")
    if config.get("format_version") != format_version:
        raise ValueError(
            f"{file}: format_version {config.get('format_version')!r}, expected {format_version}"
        )
    return config


def read_arrays(path: str | os.PathLike[str], names: Sequence[str]) -> dict[str, NDArray[Any]]:
    """Read the arrays ``names`` from ``path/arrays.npz`` with :func:`rlhf.io.read_npz` (no pickles,
    bounded sizes, zip bombs refused).

    Raises:
        ValueError: the file is missing, not a plain ``.npz`` archive, or an array is missing.
    """
    file = Path(path) / ARRAYS_FILE
    arrays = read_npz(file)
    missing = [name for name in names if name not in arrays]
    if missing:
        raise ValueError(f"{file}: array {missing[0]!r} missing")
    return {name: arrays[name] for name in names}


def read_state_dict(path: str | os.PathLike[str], device: Any = "cpu") -> dict[str, torch.Tensor]:
    """Read ``path/model.pt`` with ``torch.load(weights_only=True)`` onto ``device``.

    Raises:
        ValueError: the file is missing, corrupt, holds anything but tensors, or cannot be unpickled
            under ``weights_only`` (a hostile file).
    """
    import torch

    file = Path(path) / STATE_FILE
    if not file.is_file():
        raise ValueError(f"{file}: missing (a saved model needs its state_dict)")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # e.g. "Detected pickle protocol 4": noise here
            state = torch.load(file, map_location=device, weights_only=True)
    except Exception as e:  # UnpicklingError, EOFError, RuntimeError (zip), ...: all mean "bad file"
        first = str(e).strip().splitlines()[0] if str(e).strip() else ""
        raise ValueError(f"{file}: not a readable state_dict ({type(e).__name__}: {first})") from None
    if not isinstance(state, dict) or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()
    ):
        raise ValueError(f"{file}: expected a state_dict (names to tensors)")
    return state


_BOX_DTYPES = ("float16", "float32", "float64", "uint8", "int8", "int16", "int32", "int64")


def space_config(space: gym.Space[Any], name: str) -> tuple[dict[str, Any], dict[str, NDArray[Any]]]:
    """``(JSON description, arrays)`` of a ``Discrete`` or ``Box`` space, for :func:`space_from_config`
    (a ``Box``'s bounds go to the arrays ``{name}_low`` / ``{name}_high``).

    Raises:
        ValueError: any other space.
    """
    import gymnasium as gym
    import numpy as np

    if isinstance(space, gym.spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}, {}
    if isinstance(space, gym.spaces.Box) and np.dtype(space.dtype).name in _BOX_DTYPES:
        desc = {"type": "Box", "shape": [int(d) for d in space.shape], "dtype": np.dtype(space.dtype).name}
        return desc, {f"{name}_low": np.asarray(space.low), f"{name}_high": np.asarray(space.high)}
    raise ValueError(f"{name}: only Discrete and Box spaces are saved, got {space}")


def space_from_config(desc: Any, arrays: Mapping[str, NDArray[Any]], name: str, where: str) -> gym.Space[Any]:
    """The space :func:`space_config` described, checked (``where`` names the file in errors).

    Raises:
        ValueError: a description or bounds that do not make a valid ``Discrete`` or ``Box``.
    """
    import gymnasium as gym
    import numpy as np

    def bad(what: str) -> ValueError:
        return ValueError(f"{where}: {name}: {what}")

    if not isinstance(desc, dict):
        raise bad(f"expected a space description (JSON object), got {type(desc).__name__}")
    kind = desc.get("type")
    if kind == "Discrete":
        n, start = desc.get("n"), desc.get("start", 0)
        if not (isinstance(n, int) and isinstance(start, int) and 1 <= n <= 2**31 and abs(start) <= 2**31):
            raise bad(f"expected integers n >= 1 and start, got n={n!r}, start={start!r}")
        return gym.spaces.Discrete(n, start=start)
    if kind != "Box":
        raise bad(f"expected type Discrete or Box, got {kind!r}")
    shape, dtype = desc.get("shape"), desc.get("dtype")
    if not (isinstance(shape, list) and shape and all(isinstance(d, int) and d >= 1 for d in shape)):
        raise bad(f"expected a non-empty list of positive sizes as shape, got {shape!r}")
    if dtype not in _BOX_DTYPES:
        raise bad(f"expected a dtype in {', '.join(_BOX_DTYPES)}, got {dtype!r}")
    low, high = arrays.get(f"{name}_low"), arrays.get(f"{name}_high")
    if low is None or high is None:
        raise bad(f"the bounds {name}_low / {name}_high are missing")
    if low.shape != tuple(shape) or high.shape != tuple(shape) or low.dtype.kind not in "fiu":
        raise bad(f"expected numeric bounds of shape {tuple(shape)}, got {low.shape} and {high.shape}")
    if np.isnan(low).any() or np.isnan(high).any() or (low > high).any():
        raise bad("bounds with NaN or low > high")
    return gym.spaces.Box(low=low, high=high, shape=tuple(shape), dtype=np.dtype(dtype))
