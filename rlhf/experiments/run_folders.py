"""Run folders and interruptions: a command's claim on its ``--out``, and the single job's phases.

Run folders protect themselves (:func:`run_folder`): a folder belongs to the command recorded in its
``config.json`` and is refused to any other; an exclusive lock (``fcntl.flock`` on ``run_dir/.lock``)
makes a second run on the same folder stop with a clear message instead of racing the first.
Ctrl-C (or SIGTERM, :func:`sigterm_as_interrupt`) stops a run with :class:`RunInterrupted`, whose
message says how much is kept. :class:`PhaseCache` keeps the finished phases of a single job.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import threading
import warnings
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rlhf.experiments.cells import cell_key
from rlhf.io import read_json, read_npz, write_json, write_npz

__all__ = [
    "LOCK_NAME",
    "PhaseCache",
    "RunFolder",
    "RunFolderError",
    "RunInterrupted",
    "Stopped",
    "check_run_folder",
    "lock_run_folder",
    "run_folder",
    "run_folder_owner",
    "signal_number",
    "sigterm_as_interrupt",
]


class Stopped(KeyboardInterrupt):
    """A stop by a signal other than Ctrl-C (SIGTERM from a scheduler or ``kill``), raised in the driver."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"stopped by signal {signum}")
        self.signum = signum


class RunInterrupted(KeyboardInterrupt):
    """Ctrl-C or SIGTERM stopped a run; what was finished is kept in its run folder.

    ``str(e)`` is the one line a command prints: ``interrupted: N of M cells done and kept in DIR; run
    the same command again to resume``. ``signum`` is the signal (``128 + signum`` is the exit code).
    """

    def __init__(
        self, done: int, total: int, run_dir: Path, unit: str = "cells", signum: int = signal.SIGINT
    ):
        self.done, self.total, self.run_dir, self.unit, self.signum = (
            done,
            total,
            Path(run_dir),
            unit,
            int(signum),
        )
        super().__init__(
            f"interrupted: {done} of {total} {unit} done and kept in {run_dir}; "
            "run the same command again to resume"
        )

    def __str__(self) -> str:
        return str(self.args[0])


def signal_number(e: BaseException) -> int:
    """The signal that stopped a run (SIGINT for Ctrl-C)."""
    return int(getattr(e, "signum", signal.SIGINT))


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Turn SIGTERM (a scheduler's or `kill`'s stop) into KeyboardInterrupt, so pools shut down cleanly."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        raise Stopped(signum)

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


LOCK_NAME = ".lock"
"""The lock file of a run folder (``fcntl.flock``; holds the pid and command of the holder)."""

_held_lock = threading.Lock()
_held: dict[str, list[int]] = {}  # resolved run folder -> [fd, depth] of this process's lock


class RunFolderError(ValueError):
    """A run folder that cannot be used: not a directory, another command's, or in use by another run."""


def _holder(lock_path: Path) -> str:
    try:
        info = json.loads(lock_path.read_text()[:1000])
        return f"pid {int(info['pid'])}, {info.get('command') or 'unknown command'}"
    except (OSError, ValueError, KeyError, TypeError):
        return "another process"


@contextlib.contextmanager
def lock_run_folder(run_dir: Path, command: str | None = None, flag: str = "--out") -> Iterator[None]:
    """Hold an exclusive lock on ``run_dir`` (created if needed) while the block runs.

    Re-entrant within one process (a command that holds its folder can call :func:`run_cells` on it).
    Without ``fcntl`` (Windows) no lock is taken.

    Raises:
        RunFolderError: another live process holds the lock (the message names its pid and command).
    """
    run_dir = Path(run_dir)
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    key = str(run_dir.resolve())
    with _held_lock:
        if key in _held:
            _held[key][1] += 1
            fd = None
        else:
            lock_path = run_dir / LOCK_NAME
            try:
                fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o666)
            except OSError as e:
                raise RunFolderError(
                    f"{flag} {run_dir}: cannot create its lock file ({e.strerror or e})"
                ) from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                os.close(fd)
                raise RunFolderError(
                    f"{flag} {run_dir}: in use by another run ({_holder(lock_path)}); wait for it to finish "
                    f"or choose another {flag}"
                ) from None
            os.ftruncate(fd, 0)
            os.write(fd, json.dumps({"pid": os.getpid(), "command": command}).encode())
            _held[key] = [fd, 1]
    try:
        yield
    finally:
        with _held_lock:
            entry = _held[key]
            entry[1] -= 1
            if entry[1] == 0:
                del _held[key]
                with contextlib.suppress(OSError):
                    os.ftruncate(entry[0], 0)
                os.close(entry[0])


def run_folder_owner(run_dir: Path) -> str | None:
    """The command recorded in ``run_dir/config.json`` (``None`` if there is none).

    Raises:
        RunFolderError: ``config.json`` exists but is unreadable or names no command.
    """
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        return None
    try:
        config = read_json(path)
    except ValueError as e:
        raise RunFolderError(f"{e}; not a run folder this command can use (choose another --out)") from None
    owner = config.get("command") or config.get("experiment") if isinstance(config, dict) else None
    if not isinstance(owner, str) or not owner:
        raise RunFolderError(
            f"{path}: names no command; not a run folder this command can use (choose another --out)"
        )
    return owner


def _probe_lock(run_dir: Path, flag: str) -> None:
    """Raise :class:`RunFolderError` if another process holds ``run_dir``'s lock (creates nothing)."""
    lock_path = run_dir / LOCK_NAME
    if str(run_dir.resolve()) in _held or not lock_path.is_file():
        return
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        return
    try:
        fd = os.open(lock_path, os.O_RDONLY)
    except OSError:
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        raise RunFolderError(
            f"{flag} {run_dir}: in use by another run ({_holder(lock_path)}); wait for it to finish "
            f"or choose another {flag}"
        ) from None
    finally:
        os.close(fd)


def check_run_folder(run_dir: Path, command: str, flag: str = "--out") -> None:
    """Refuse ``run_dir`` unless it is free, this command's, or not yet a run folder — writing nothing,
    so a command can check its ``--out`` before it reads its inputs or computes anything.

    Raises:
        RunFolderError: ``run_dir`` is a file, another command's run folder, holds results without
            a ``config.json`` saying whose they are, or is locked by another live run.
    """
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise RunFolderError(f"{flag} {run_dir}: exists and is not a directory; choose a folder for the run")
    if not run_dir.is_dir():
        return
    _probe_lock(run_dir, flag)  # a live run's folder: say so first, whatever it holds yet
    owner = run_folder_owner(run_dir)
    if owner is None:
        if (run_dir / "results.json").exists() or (run_dir / "cells").is_dir():
            raise RunFolderError(
                f"{flag} {run_dir}: holds results but no config.json saying which command wrote them; "
                f"`train.py {command}` will not write into it (choose another {flag})"
            )
    elif owner != command:
        raise RunFolderError(
            f"{flag} {run_dir}: is the run folder of `train.py {owner}`; `train.py {command}` will not "
            f"overwrite it (choose another {flag}, or remove that folder)"
        )


@dataclass(frozen=True)
class RunFolder:
    """A run folder held by one command (see :func:`run_folder`)."""

    path: Path
    command: str

    def write_config(self, config: Mapping[str, Any]) -> None:
        """Write ``config.json`` (atomically) with ``"command"`` first."""
        write_json(
            self.path / "config.json",
            {"command": self.command, **{k: v for k, v in config.items() if k != "command"}},
        )


@contextlib.contextmanager
def run_folder(run_dir: Path, command: str, *, flag: str = "--out", lock: bool = True) -> Iterator[RunFolder]:
    """Claim ``run_dir`` for ``command`` while the block runs: check it (:func:`check_run_folder`), create
    it, hold its lock (:func:`lock_run_folder`; ``lock=False`` for read-mostly work beside a live run)
    and check again under the lock.

    Raises:
        RunFolderError: as :func:`check_run_folder`, or the folder cannot be created, or another run
            holds it.
    """
    run_dir = Path(run_dir)
    check_run_folder(run_dir, command, flag)
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise RunFolderError(f"{flag} {run_dir}: cannot create the folder ({e.strerror or e})") from None
    with lock_run_folder(run_dir, command, flag) if lock else contextlib.nullcontext():
        check_run_folder(run_dir, command, flag)  # a run that started meanwhile may have claimed it
        yield RunFolder(run_dir, command)


# --------------------------------------------------------------------------- phases of a single job


class PhaseCache:
    """Finished phases of a job, kept in ``run_dir/phases/`` keyed by their settings, so a rerun resumes.

    A phase's result is a dict of arrays (stored in ``<name>.npz``) and JSON values (``<name>.json``,
    written last, with the settings' key). :meth:`run` returns the stored result when the key matches
    and otherwise computes, stores and returns it — round-tripped through the files in both cases, so a
    fresh and a resumed run continue from identical values.
    """

    def __init__(self, run_dir: Path, settings: Mapping[str, Any], version: int = 1) -> None:
        self.folder = Path(run_dir) / "phases"
        self.settings = {"version": version, **dict(settings)}
        self.done: list[str] = []
        self.reused: list[str] = []

    def key(self, name: str) -> str:
        return cell_key({"phase": name, **self.settings})

    def stored(self, name: str) -> bool:
        """Whether phase ``name`` is stored with the current settings (its arrays not yet read)."""
        path = self.folder / f"{name}.json"
        try:
            meta = read_json(path) if path.is_file() else None
        except ValueError:
            return False
        return (
            isinstance(meta, dict)
            and meta.get("key") == self.key(name)
            and (self.folder / f"{name}.npz").is_file()
        )

    def run(self, name: str, fn: Callable[[], Mapping[str, Any]]) -> dict[str, Any]:
        """The result of phase ``name``: stored if its key matches, else ``fn()`` (then stored)."""
        stored = self._load(name)
        if stored is not None:
            self.done.append(name)
            self.reused.append(name)
            return stored
        result = dict(fn())
        arrays = {k: v for k, v in result.items() if isinstance(v, np.ndarray)}
        values = {k: v for k, v in result.items() if k not in arrays}
        write_npz(self.folder / f"{name}.npz", **arrays)
        write_json(
            self.folder / f"{name}.json", {"key": self.key(name), "arrays": sorted(arrays), "values": values}
        )
        self.done.append(name)
        loaded = self._load(name)
        assert loaded is not None
        return loaded

    def _load(self, name: str) -> dict[str, Any] | None:
        meta_path, npz_path = self.folder / f"{name}.json", self.folder / f"{name}.npz"
        if not meta_path.is_file() or not npz_path.is_file():
            return None
        try:
            meta = read_json(meta_path)
            if not isinstance(meta, dict) or meta.get("key") != self.key(name):
                return None
            arrays = read_npz(npz_path)
        except ValueError as e:
            warnings.warn(f"{e}; phase {name!r} will be recomputed", stacklevel=3)
            return None
        if sorted(arrays) != sorted(meta.get("arrays", [])):
            return None
        return {**meta["values"], **arrays}

    def interrupted(self, total: int, e: BaseException) -> RunInterrupted:
        """The :class:`RunInterrupted` to raise when the job stops after ``len(done)`` of ``total`` phases."""
        return RunInterrupted(
            len(self.done), total, self.folder.parent, unit="phases", signum=signal_number(e)
        )
