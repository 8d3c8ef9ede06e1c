"""Resumable, parallel evaluation of a function over a grid of JSON-able cells.

A *cell* is a small JSON-able ``dict`` that fully describes one unit of work (an MDP, a dataset
size, a model, a seed, ...). :func:`run_cells` calls a top-level function ``fn(cell) -> dict`` on
every cell and stores each finished cell's result, with the cell itself, atomically in
``run_dir/cells/<key>.json``. A rerun over the same cells loads the finished files and computes only
the missing ones, so an interrupted sweep (killed, crashed, Ctrl-C) continues where it stopped and
never recomputes or duplicates a cell.

Backends:

* ``"serial"``: in this process, in order (debugging, tiny runs), with one torch thread while it runs;
* ``"process"`` (default): a local :class:`concurrent.futures.ProcessPoolExecutor` with the
  ``spawn`` start method (safe with torch and threads), one BLAS/torch thread per worker;
* ``"ray"``: the same cells as Ray tasks (``pip install 'regret-rlhf[ray]'``). With ``RAY_ADDRESS``
  set (or Ray already initialised) the tasks go to that cluster; otherwise a local Ray with
  ``n_workers`` CPUs is started and shut down again. Results travel back to the driver, which alone
  writes the cell files, so workers need no shared file system.

Run folders protect themselves (:func:`run_folder`): a folder belongs to the command recorded in its
``config.json`` and is refused to any other; an exclusive lock (``fcntl.flock`` on ``run_dir/.lock``)
makes a second run on the same folder stop with a clear message instead of racing the first.
Ctrl-C (or SIGTERM) stops the workers and raises :class:`RunInterrupted`, whose message says how many
cells are kept; workers exit on their own when the driver dies (``PR_SET_PDEATHSIG`` on Linux, a
parent-pid watchdog elsewhere).

Example::

    def square(cell):               # top-level, so it can be pickled
        return {"y": cell["x"] ** 2}

    results = run_cells([{"x": i} for i in range(10)], square, Path("runs/demo"))
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import signal
import sys
import threading
import time
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from rlhf.io import json_default, read_json, write_json

Backend = Literal["serial", "process", "ray"]
BACKENDS: tuple[str, ...] = ("serial", "process", "ray")

CELL_FORMAT_VERSION = 1
"""Version of the ``cells/<key>.json`` record format."""

#: Environment variables that cap the thread pools of BLAS / OpenMP / torch in worker processes.
_THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS")

RAY_INSTALL_HINT = "pip install 'regret-rlhf[ray]' (or: pip install 'ray>=2.9')"


# --------------------------------------------------------------------------- keys and records


def canonical_json(cell: Mapping[str, Any]) -> str:
    """The cell as canonical JSON: sorted keys, no spaces, no NaN (raises ``ValueError`` otherwise)."""
    if not isinstance(cell, Mapping):
        raise ValueError(f"cell: expected a dict of JSON values, got {type(cell).__name__}")
    try:
        return json.dumps(cell, sort_keys=True, separators=(",", ":"), allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ValueError(
            f"cell {cell!r} is not JSON-able ({e}); use str/int/float/bool/list/dict values"
        ) from None


def cell_key(cell: Mapping[str, Any]) -> str:
    """A stable file-name-safe key of a cell: the first 20 hex digits of SHA-256 of its canonical JSON.

    Key order and ``tuple``/``list`` spelling do not matter; any change of a value gives another key.
    """
    return hashlib.sha256(canonical_json(cell).encode()).hexdigest()[:20]


def _cells_dir(run_dir: Path) -> Path:
    return Path(run_dir) / "cells"


def cell_path(run_dir: Path, cell: Mapping[str, Any]) -> Path:
    """Where :func:`run_cells` stores the result of ``cell``."""
    return _cells_dir(run_dir) / f"{cell_key(cell)}.json"


def load_finished_cells(run_dir: Path) -> dict[str, dict[str, Any]]:
    """All finished cell records in ``run_dir/cells``: ``{key: {"cell", "result", "seconds", ...}}``.

    Unreadable files (which atomic writes should make impossible) are skipped with a warning.
    """
    out: dict[str, dict[str, Any]] = {}
    folder = _cells_dir(run_dir)
    if not folder.is_dir():
        return out
    for path in sorted(folder.glob("*.json")):
        if path.name.startswith("."):
            continue
        record = _read_record(path)
        if record is not None:
            out[path.stem] = record
    return out


def _read_record(path: Path) -> dict[str, Any] | None:
    try:
        record = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        warnings.warn(f"{path}: unreadable cell record ({e}); the cell will be recomputed", stacklevel=3)
        return None
    if not isinstance(record, dict) or "cell" not in record or "result" not in record:
        warnings.warn(f"{path}: not a cell record; the cell will be recomputed", stacklevel=3)
        return None
    return record


def _jsonable(result: Any, cell: Mapping[str, Any]) -> dict[str, Any]:
    """Round-trip a result through JSON so fresh and reloaded results are identical."""
    if not isinstance(result, Mapping):
        raise TypeError(
            f"cell {dict(cell)!r}: the cell function returned {type(result).__name__}, expected a dict"
        )
    return json.loads(json.dumps(dict(result), default=json_default))


# --------------------------------------------------------------------------- workers


def _limit_threads_in_this_process() -> None:
    torch = sys.modules.get("torch")
    if torch is not None and torch.get_num_threads() != 1:
        torch.set_num_threads(1)


def _call(fn: Callable[[Mapping[str, Any]], dict], cell: Mapping[str, Any]) -> tuple[dict, float, float]:
    """Run one cell in a worker: one thread; wall and CPU time of this process measured."""
    _limit_threads_in_this_process()
    t0, c0 = time.perf_counter(), time.process_time()
    result = fn(cell)
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    _limit_threads_in_this_process()
    return result, seconds, cpu


@contextlib.contextmanager
def _single_threaded_children() -> Iterator[None]:
    """While the pool starts its workers, have them inherit one-thread BLAS/OpenMP settings."""
    saved = {k: os.environ.get(k) for k in _THREAD_ENV}
    try:
        for k in _THREAD_ENV:
            os.environ[k] = "1"
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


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


def _signum(e: BaseException) -> int:
    return int(getattr(e, "signum", signal.SIGINT))


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """Turn SIGTERM (a scheduler's or `kill`'s stop) into KeyboardInterrupt, so pools shut down cleanly."""
    import signal
    import threading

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


def default_n_workers() -> int:
    """The CPUs this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


# --------------------------------------------------------------------------- run folders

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
        from rlhf.io import write_npz

        write_npz(self.folder / f"{name}.npz", **arrays)
        write_json(
            self.folder / f"{name}.json", {"key": self.key(name), "arrays": sorted(arrays), "values": values}
        )
        self.done.append(name)
        loaded = self._load(name)
        assert loaded is not None
        return loaded

    def _load(self, name: str) -> dict[str, Any] | None:
        from rlhf.io import read_npz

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
        return RunInterrupted(len(self.done), total, self.folder.parent, unit="phases", signum=_signum(e))


# --------------------------------------------------------------------------- worker processes


def _worker_init(parent_pid: int) -> None:
    """In each pool worker: leave Ctrl-C to the driver, and exit when the driver dies."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    exit_with_parent(parent_pid)


def exit_with_parent(parent_pid: int, poll_seconds: float = 1.0) -> None:
    """Make this process exit when ``parent_pid`` (its parent) dies.

    On Linux ``prctl(PR_SET_PDEATHSIG, SIGKILL)`` (through ctypes) kills it at once; everywhere a daemon
    thread also checks ``os.getppid()`` every ``poll_seconds`` and exits when the parent has changed.
    """
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            pr_set_pdeathsig = 1
            libc.prctl(pr_set_pdeathsig, int(signal.SIGKILL), 0, 0, 0)
    if os.getppid() != parent_pid:  # the parent died before the line above
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(poll_seconds)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


# --------------------------------------------------------------------------- the runner


def run_cells(
    cells: Sequence[Mapping[str, Any]],
    fn: Callable[[Mapping[str, Any]], dict],
    run_dir: Path,
    *,
    backend: Backend = "process",
    n_workers: int | None = None,
    progress: bool = True,
    desc: str | None = None,
    verbose: bool = True,
) -> list[dict]:
    """Evaluate ``fn`` on every cell, resuming from the cells already stored in ``run_dir``.

    Args:
        cells: JSON-able dicts, one per unit of work; equal cells (same canonical JSON) are computed once.
        fn: a **top-level** (picklable) function ``cell -> dict`` of JSON-able values. It must be
            deterministic in the cell (seed any randomness from the cell) for resumed runs to mean
            anything.
        run_dir: the run folder; results go to ``run_dir/cells/<cell_key(cell)>.json`` as
            ``{"format_version", "key", "cell", "result", "seconds", "cpu_seconds"}`` (the cell's wall
            and CPU time in its worker), written atomically as each cell finishes.
        backend: ``"serial"``, ``"process"`` (local process pool) or ``"ray"``.
        n_workers: parallel workers (default: the CPUs available; for Ray without a cluster address,
            the CPUs of the local Ray).
        progress: show a tqdm progress bar (on stderr).
        desc: label of the progress bar.
        verbose: say on stderr when cells are reused (``resuming: K of M cells already done in DIR``).

    Returns:
        The result dicts in the order of ``cells`` (JSON round-tripped, so a fresh and a resumed run
        return identical values).

    Raises:
        ValueError: a cell is not JSON-able, an unknown backend, a bad ``n_workers``, Ray missing for
            ``backend="ray"``, or a stored record whose cell differs from the cell with its key.
        RunFolderError: another live process holds ``run_dir`` (:func:`lock_run_folder`).
        RunInterrupted: Ctrl-C or SIGTERM; the workers are stopped, finished cells are kept.
        Exception: the first exception raised by ``fn``, re-raised with a note naming the cell;
            cells finished before it are kept on disk, pending ones are cancelled.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend: expected one of {', '.join(BACKENDS)}, got {backend!r}")
    if n_workers is not None and (not isinstance(n_workers, int) or n_workers < 1):
        raise ValueError(f"n_workers: expected a positive integer or None, got {n_workers!r}")
    run_dir = Path(run_dir)
    keys = [cell_key(c) for c in cells]
    unique: dict[str, Mapping[str, Any]] = {}
    for k, c in zip(keys, cells):
        unique.setdefault(k, c)

    folder = _cells_dir(run_dir)
    folder.mkdir(parents=True, exist_ok=True)
    with lock_run_folder(run_dir):
        return _run_cells_locked(keys, unique, fn, run_dir, backend, n_workers, progress, desc, verbose)


def _run_cells_locked(
    keys: list[str],
    unique: dict[str, Mapping[str, Any]],
    fn: Callable[[Mapping[str, Any]], dict],
    run_dir: Path,
    backend: Backend,
    n_workers: int | None,
    progress: bool,
    desc: str | None,
    verbose: bool,
) -> list[dict]:
    folder = _cells_dir(run_dir)
    # Only this process may write here now (the lock), so temporary files are a killed run's leftovers.
    for stale in folder.glob(".*.tmp"):
        stale.unlink(missing_ok=True)

    results: dict[str, dict] = {}
    for k, c in unique.items():
        path = folder / f"{k}.json"
        if not path.exists():
            continue
        record = _read_record(path)
        if record is None:
            continue
        if canonical_json(record["cell"]) != canonical_json(c):
            raise ValueError(
                f"{path}: stored cell {record['cell']!r} differs from the cell {dict(c)!r} with the same key; "
                "remove the file or use another run folder"
            )
        results[k] = record["result"]
    missing = [(k, c) for k, c in unique.items() if k not in results]
    if verbose and results:
        print(
            f"resuming: {len(results)} of {len(unique)} cells already done in {run_dir}",
            file=sys.stderr,
            flush=True,
        )

    bar = _progress_bar(len(unique), len(results), progress, desc or f"cells ({backend})")

    def finish(key: str, result: Any, seconds: float, cpu_seconds: float) -> None:
        cell = unique[key]
        result = _jsonable(result, cell)
        record = {
            "format_version": CELL_FORMAT_VERSION,
            "key": key,
            "cell": dict(cell),
            "result": result,
            "seconds": seconds,
            "cpu_seconds": cpu_seconds,
        }
        write_json(folder / f"{key}.json", record)
        results[key] = result
        bar.update(1)

    try:
        if missing:
            with _sigterm_as_interrupt():
                if backend == "serial":
                    _run_serial(missing, fn, finish)
                elif backend == "process":
                    _run_process(missing, fn, finish, n_workers)
                else:
                    _run_ray(missing, fn, finish, n_workers)
    except KeyboardInterrupt as e:
        bar.close()
        raise RunInterrupted(len(results), len(unique), run_dir, signum=_signum(e)) from None
    finally:
        bar.close()
    return [results[k] for k in keys]


def _progress_bar(total: int, initial: int, enabled: bool, desc: str) -> Any:
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, disable=not enabled, desc=desc, unit="cell", dynamic_ncols=True)


def _annotate(e: BaseException, key: str, cell: Mapping[str, Any]) -> BaseException:
    with contextlib.suppress(AttributeError):  # add_note is Python >= 3.11
        e.add_note(f"while running cell {key}: {canonical_json(cell)}")
    return e


def _run_serial(
    missing: list[tuple[str, Mapping[str, Any]]],
    fn: Callable[[Mapping[str, Any]], dict],
    finish: Callable[[str, Any, float, float], None],
) -> None:
    # Like the pool's workers, compute with one torch thread (tiny ops spin on more); restore after.
    torch = sys.modules.get("torch")
    saved = torch.get_num_threads() if torch is not None else None
    try:
        for key, cell in missing:
            try:
                result, seconds, cpu = _call(fn, cell)
            except Exception as e:
                raise _annotate(e, key, cell) from None
            finish(key, result, seconds, cpu)
    finally:
        torch = sys.modules.get("torch")
        if torch is not None:
            torch.set_num_threads(saved if saved is not None else default_n_workers())


def _run_process(
    missing: list[tuple[str, Mapping[str, Any]]],
    fn: Callable[[Mapping[str, Any]], dict],
    finish: Callable[[str, Any, float, float], None],
    n_workers: int | None,
) -> None:
    import multiprocessing as mp

    workers = min(n_workers or default_n_workers(), len(missing))
    others = {p.pid for p in mp.active_children()}
    with _single_threaded_children():
        pool = ProcessPoolExecutor(
            max_workers=workers,
            mp_context=mp.get_context("spawn"),
            initializer=_worker_init,
            initargs=(os.getpid(),),
        )
        # Start every worker now, while the one-thread environment is in place.
        futures: dict[Future, str] = {}
        cells = dict(missing)
        try:
            for key, cell in missing:
                futures[pool.submit(_call, fn, cell)] = key
            pending = set(futures)
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in sorted(done, key=lambda f: futures[f]):
                    key = futures[fut]
                    try:
                        result, seconds, cpu = fut.result()
                    except Exception as e:
                        raise _annotate(e, key, cells[key]) from None
                    finish(key, result, seconds, cpu)
        except BaseException as e:
            if isinstance(e, KeyboardInterrupt):  # stop now; running cells are lost, finished ones kept
                # The workers ignore SIGINT (their initializer): stop the pool's processes, no others.
                for proc in mp.active_children():
                    if proc.pid not in others:
                        proc.terminate()
            pool.shutdown(wait=True, cancel_futures=True)
            raise
        pool.shutdown(wait=True)


def _run_ray(
    missing: list[tuple[str, Mapping[str, Any]]],
    fn: Callable[[Mapping[str, Any]], dict],
    finish: Callable[[str, Any, float, float], None],
    n_workers: int | None,
) -> None:
    try:
        import ray
    except ImportError:
        raise ValueError(f"backend 'ray' needs Ray, an optional extra: {RAY_INSTALL_HINT}") from None

    started = False
    if not ray.is_initialized():
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        if not os.environ.get("RAY_ADDRESS"):
            kwargs["num_cpus"] = n_workers or default_n_workers()
            # A local Ray's workers should import what this process imports (e.g. a test module).
            path = os.pathsep.join(p for p in sys.path if p and Path(p).is_dir())
            kwargs["runtime_env"] = {"env_vars": {"PYTHONPATH": path}}
        ray.init(**kwargs)
        started = True
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(_call)
        fn_ref = ray.put(fn)
        refs = {remote.remote(fn_ref, cell): key for key, cell in missing}
        cells = dict(missing)
        pending = list(refs)
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    key = refs[ref]
                    try:
                        result, seconds, cpu = ray.get(ref)
                    except ray.exceptions.RayTaskError as e:
                        cause = e.as_instanceof_cause() if hasattr(e, "as_instanceof_cause") else e
                        raise _annotate(cause, key, cells[key]) from None
                    finish(key, result, seconds, cpu)
        except BaseException:
            for ref in pending:
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)
            raise
    finally:
        if started:
            ray.shutdown()
