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

The pieces live in :mod:`rlhf.experiments.cells` (keys and records), :mod:`rlhf.experiments.backends`
(serial, process pool, Ray) and :mod:`rlhf.experiments.run_folders` (folders, locks, interruptions,
phases); their public names are importable from here too.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from rlhf.experiments.backends import (
    BACKENDS,
    RAY_INSTALL_HINT,
    Backend,
    CellFunction,
    Finish,
    default_n_workers,
    exit_with_parent,
    run_process,
    run_ray,
    run_serial,
)
from rlhf.experiments.cells import (
    CELL_FORMAT_VERSION,
    canonical_json,
    cell_key,
    cell_path,
    cells_dir,
    jsonable_result,
    load_finished_cells,
    read_record,
)
from rlhf.experiments.run_folders import (
    LOCK_NAME,
    PhaseCache,
    RunFolder,
    RunFolderError,
    RunInterrupted,
    Stopped,
    check_run_folder,
    lock_run_folder,
    run_folder,
    run_folder_owner,
    signal_number,
    sigterm_as_interrupt,
)
from rlhf.io import write_json

__all__ = [
    "BACKENDS",
    "CELL_FORMAT_VERSION",
    "LOCK_NAME",
    "RAY_INSTALL_HINT",
    "Backend",
    "PhaseCache",
    "RunFolder",
    "RunFolderError",
    "RunInterrupted",
    "Stopped",
    "canonical_json",
    "cell_key",
    "cell_path",
    "check_run_folder",
    "default_n_workers",
    "exit_with_parent",
    "load_finished_cells",
    "lock_run_folder",
    "run_cells",
    "run_folder",
    "run_folder_owner",
]


def run_cells(
    cells: Sequence[Mapping[str, Any]],
    fn: CellFunction,
    run_dir: Path,
    *,
    backend: Backend = "process",
    n_workers: int | None = None,
    progress: bool = True,
    desc: str | None = None,
    verbose: bool = True,
) -> list[dict[str, Any]]:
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

    folder = cells_dir(run_dir)
    folder.mkdir(parents=True, exist_ok=True)
    with lock_run_folder(run_dir):
        return _run_cells_locked(keys, unique, fn, run_dir, backend, n_workers, progress, desc, verbose)


def _run_cells_locked(
    keys: list[str],
    unique: dict[str, Mapping[str, Any]],
    fn: CellFunction,
    run_dir: Path,
    backend: Backend,
    n_workers: int | None,
    progress: bool,
    desc: str | None,
    verbose: bool,
) -> list[dict[str, Any]]:
    folder = cells_dir(run_dir)
    # Only this process may write here now (the lock), so temporary files are a killed run's leftovers.
    for stale in folder.glob(".*.tmp"):
        stale.unlink(missing_ok=True)

    results = _stored_results(folder, unique)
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
        result = jsonable_result(result, cell)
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
            with sigterm_as_interrupt():
                _dispatch(backend, missing, fn, finish, n_workers)
    except KeyboardInterrupt as e:
        bar.close()
        raise RunInterrupted(len(results), len(unique), run_dir, signum=signal_number(e)) from None
    finally:
        bar.close()
    return [results[k] for k in keys]


def _stored_results(folder: Path, unique: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """The results of the cells already stored in ``folder`` (a record whose cell differs: ValueError)."""
    results: dict[str, dict[str, Any]] = {}
    for k, c in unique.items():
        path = folder / f"{k}.json"
        record = read_record(path) if path.exists() else None
        if record is None:
            continue
        if canonical_json(record["cell"]) != canonical_json(c):
            raise ValueError(
                f"{path}: stored cell {record['cell']!r} differs from the cell {dict(c)!r} with the same key; "
                "remove the file or use another run folder"
            )
        results[k] = record["result"]
    return results


def _dispatch(
    backend: Backend,
    missing: list[tuple[str, Mapping[str, Any]]],
    fn: CellFunction,
    finish: Finish,
    n_workers: int | None,
) -> None:
    if backend == "serial":
        run_serial(missing, fn, finish)
    elif backend == "process":
        run_process(missing, fn, finish, n_workers)
    else:
        run_ray(missing, fn, finish, n_workers)


def _progress_bar(total: int, initial: int, enabled: bool, desc: str) -> Any:
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, disable=not enabled, desc=desc, unit="cell", dynamic_ncols=True)
