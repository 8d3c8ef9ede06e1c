"""Where cells run: this process, a local process pool, or Ray (the backends of :func:`~rlhf.experiments.runner.run_cells`).

* ``"serial"``: in this process, in order (debugging, tiny runs), with one torch thread while it runs;
* ``"process"``: local worker processes (one :class:`concurrent.futures.ProcessPoolExecutor` of one
  process each, ``spawn`` start method: safe with torch and threads), one BLAS/torch thread per worker.
  Workers are warm: they import the cell function's module when they start and keep their caches;
  the cells of one MDP go to one worker in a row (:func:`affinity_group`). Workers ignore Ctrl-C (the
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
from collections import deque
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
    "affinity_group",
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


def _worker_init(parent_pid: int, fn: CellFunction | None = None) -> None:
    """In each pool worker: leave Ctrl-C to the driver, and exit when the driver dies. ``fn`` (the cell
    function, unpickled on the way in) has imported its module by now: the worker is warm before its
    first cell; one torch thread from the start."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    exit_with_parent(parent_pid)
    del fn
    _limit_threads_in_this_process()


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


class _AffinityQueue:
    """Cells grouped by :func:`affinity_group`, handed out so that a worker finishes one group before it
    starts another (its caches of that group's MDP are then reused by every later cell of it); once no
    group is left unstarted, a free worker takes cells from the end of the largest group left."""

    def __init__(self, missing: Pending) -> None:
        self.groups: dict[str, deque[tuple[str, Mapping[str, Any]]]] = {}
        for key, cell in missing:
            self.groups.setdefault(affinity_group(cell), deque()).append((key, cell))
        self.unstarted = deque(self.groups)

    def take(self, group: str | None) -> tuple[str, tuple[str, Mapping[str, Any]]] | None:
        """``(group, (key, cell))`` for a worker whose last group was ``group``; None when all are out."""
        if group is not None and self.groups.get(group):
            return group, self.groups[group].popleft()
        while self.unstarted:
            g = self.unstarted.popleft()
            if self.groups[g]:
                return g, self.groups[g].popleft()
        largest = max(self.groups, key=lambda g: len(self.groups[g]), default=None)
        if largest is None or not self.groups[largest]:
            return None
        return largest, self.groups[largest].pop()


def affinity_group(cell: Mapping[str, Any]) -> str:
    """The group of a cell for the process backend's scheduling: its ``"mdp"`` entry (the MDP spec of the
    experiments' cells), else the empty group."""
    return canonical_json(cell["mdp"]) if "mdp" in cell else ""


def run_process(
    missing: Pending,
    fn: CellFunction,
    finish: Finish,
    n_workers: int | None,
) -> None:
    """Run cells on ``n_workers`` warm worker processes (``spawn``), one pool of one process each.

    A worker imports ``fn``'s module once, when it starts (its initializer unpickles ``fn``, so the first
    cell does not pay for importing torch), and is fed the cells of one MDP (:func:`affinity_group`)
    one after the other, so the per-process caches of that MDP (:mod:`rlhf.experiments.domain`, the
    policy solvers) serve all its later cells. Two cells are kept in flight per worker, so it never
    waits for the driver between cells. Results do not depend on the schedule (cells are seeded by
    themselves).
    """
    import multiprocessing as mp

    workers = min(n_workers or default_n_workers(), len(missing))
    others = {p.pid for p in mp.active_children()}
    queue = _AffinityQueue(missing)
    cells = dict(missing)
    with _single_threaded_children():
        pools = [
            ProcessPoolExecutor(
                max_workers=1,
                mp_context=mp.get_context("spawn"),
                initializer=_worker_init,
                initargs=(os.getpid(), fn),
            )
            for _ in range(workers)
        ]
        futures: dict[Future[tuple[dict[str, Any], float, float]], tuple[str, int]] = {}
        groups: list[str | None] = [None] * workers

        def feed(i: int) -> None:
            nxt = queue.take(groups[i])
            if nxt is not None:
                groups[i], (key, cell) = nxt
                futures[pools[i].submit(call_cell, fn, cell)] = (key, i)

        try:
            for i in range(workers):
                feed(i)
                feed(i)
            while futures:
                done, _ = wait(list(futures), return_when=FIRST_COMPLETED)
                for fut in sorted(done, key=lambda f: futures[f][0]):
                    key, i = futures.pop(fut)
                    _finish_one(fut, key, cells[key], finish)
                    feed(i)
        except BaseException as e:
            _stop(pools, others, interrupted=isinstance(e, KeyboardInterrupt))
            raise
        for pool in pools:
            pool.shutdown(wait=True)


def _finish_one(
    fut: Future[tuple[dict[str, Any], float, float]], key: str, cell: Mapping[str, Any], finish: Finish
) -> None:
    try:
        result, seconds, cpu = fut.result()
    except Exception as e:
        raise _annotate(e, key, cell) from None
    finish(key, result, seconds, cpu)


def _stop(pools: list[ProcessPoolExecutor], others: set[int | None], interrupted: bool) -> None:
    """Cancel what has not started; on Ctrl-C also stop the running cells (finished ones are kept)."""
    import multiprocessing as mp

    if interrupted:
        # The workers ignore SIGINT (their initializer): stop the pools' processes, no others.
        for proc in mp.active_children():
            if proc.pid not in others:
                proc.terminate()
    for pool in pools:
        pool.shutdown(wait=True, cancel_futures=True)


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
