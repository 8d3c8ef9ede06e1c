"""Where cells run: this process, a local process pool, or Ray (the backends of :func:`~rlhf.experiments.runner.run_cells`).

* ``"serial"``: in this process, in order (debugging, tiny runs), with one torch thread while it runs;
* ``"process"``: a local :class:`concurrent.futures.ProcessPoolExecutor` with the ``spawn`` start
  method (safe with torch and threads), one BLAS/torch thread per worker; workers ignore Ctrl-C (the
  driver stops them) and exit when the driver dies (:func:`exit_with_parent`);
* ``"ray"``: the same cells as Ray tasks. With ``RAY_ADDRESS`` set (or Ray already initialised) the
  tasks go to that cluster; otherwise a local Ray with ``n_workers`` CPUs is started and shut down.

Each backend calls ``finish(key, result, seconds, cpu_seconds)`` in the driver as cells finish; the
first exception of a cell is re-raised with a note naming the cell.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any, Literal

from rlhf.experiments.cells import canonical_json

__all__ = [
    "BACKENDS",
    "RAY_INSTALL_HINT",
    "Backend",
    "CellFunction",
    "Finish",
    "call_cell",
    "default_n_workers",
    "exit_with_parent",
    "run_process",
    "run_ray",
    "run_serial",
]

Backend = Literal["serial", "process", "ray"]
BACKENDS: tuple[str, ...] = ("serial", "process", "ray")
CellFunction = Callable[[Mapping[str, Any]], dict[str, Any]]
"""A top-level (picklable) function ``cell -> dict`` of JSON-able values."""
Finish = Callable[[str, Any, float, float], None]
"""``finish(key, result, seconds, cpu_seconds)``, called in the driver as each cell finishes."""
Pending = Sequence[tuple[str, Mapping[str, Any]]]

#: Environment variables that cap the thread pools of BLAS / OpenMP / torch in worker processes.
_THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS")

RAY_INSTALL_HINT = "pip install 'regret-rlhf[ray]' (or: pip install 'ray>=2.9')"


def _limit_threads_in_this_process() -> None:
    torch = sys.modules.get("torch")
    if torch is not None and torch.get_num_threads() != 1:
        torch.set_num_threads(1)


def call_cell(fn: CellFunction, cell: Mapping[str, Any]) -> tuple[dict[str, Any], float, float]:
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


def default_n_workers() -> int:
    """The CPUs this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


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


def _annotate(e: BaseException, key: str, cell: Mapping[str, Any]) -> BaseException:
    with contextlib.suppress(AttributeError):  # add_note is Python >= 3.11
        e.add_note(f"while running cell {key}: {canonical_json(cell)}")
    return e


def run_serial(
    missing: Pending,
    fn: CellFunction,
    finish: Finish,
) -> None:
    # Like the pool's workers, compute with one torch thread (tiny ops spin on more); restore after.
    torch = sys.modules.get("torch")
    saved = torch.get_num_threads() if torch is not None else None
    try:
        for key, cell in missing:
            try:
                result, seconds, cpu = call_cell(fn, cell)
            except Exception as e:
                raise _annotate(e, key, cell) from None
            finish(key, result, seconds, cpu)
    finally:
        torch = sys.modules.get("torch")
        if torch is not None:
            torch.set_num_threads(saved if saved is not None else default_n_workers())


def run_process(
    missing: Pending,
    fn: CellFunction,
    finish: Finish,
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
        futures: dict[Future[tuple[dict[str, Any], float, float]], str] = {}
        cells = dict(missing)
        try:
            for key, cell in missing:
                futures[pool.submit(call_cell, fn, cell)] = key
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


def run_ray(
    missing: Pending,
    fn: CellFunction,
    finish: Finish,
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
        remote = ray.remote(num_cpus=1, max_retries=0)(call_cell)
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
                        error: Any = e  # Ray's exception API is untyped
                        cause = error.as_instanceof_cause() if hasattr(error, "as_instanceof_cause") else e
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
