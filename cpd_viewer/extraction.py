"""The one extraction service: feature jobs in worker processes that write the feature cache.

The workspace (``Workspace.compute_features``: one job per scan, the CPD vector and the model's
feature set) and the evaluation (``evaluation.extract``: one job per fastener, every method and
config, the fastener's reference scan first) both run their jobs through :func:`run_jobs`:

* **Processes**: a ``spawn`` pool (no fork after Open3D/TBB threads exist) of ``workers``
  processes (default 2, both cores), each single-threaded (``OMP_NUM_THREADS=1`` ...: two
  processes on two cores, not two x N threads), with glibc's allocator told to keep scan-sized
  buffers (:func:`tune_malloc`). ``workers <= 1`` or a single job runs in this
  process, with the same code path.
* **Worker state**: ``init(*initargs)`` runs once per process and fills :func:`worker_state`
  (the template, an open ``FeatureCache``, the dataset ...). If it raises, every job of that
  process fails with its message (a pool whose initializer raises would otherwise respawn
  workers forever); in-process, the error is raised as :class:`ExtractionError`.
* **Cache writes**: jobs write their entries (:func:`vector_entry`, :func:`failure_entry`) to
  the cache themselves, one transaction per scan, so an interrupted run keeps everything finished.
* **Errors**: an exception of one job in a worker is that job's error (``on_error``), the others
  go on; in-process it propagates. **Progress**: a job calls :func:`report_progress` (per scan);
  the parent's ``on_progress`` gets the counts. **Cancel**: a set ``threading.Event`` stops
  submitting and cancels the jobs not started; running ones finish.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue as _queue
import threading
from collections.abc import Callable, Iterable, Iterator, Mapping
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

from cpd_viewer.errors import CpdError

J = TypeVar("J")
R = TypeVar("R")

THREAD_ENV = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "NUMBA_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "NUMEXPR_NUM_THREADS",
)
"""Thread-count variables set to 1 for the worker processes."""
MESSAGE_CHARS = 500
"""Failure messages stored in the cache are cut to this length."""
MALLOC_MMAP_THRESHOLD = 32 * 2**20
"""Worker processes (glibc): allocations below this come from the heap, not a fresh ``mmap``
(glibc's largest allowed value on 64-bit; a full-resolution scan's (N, 3) float64 array is ~29 MB)."""
MALLOC_TRIM_THRESHOLD = 256 * 2**20
"""Worker processes (glibc): free memory at the top of the heap is given back to the system only
above this, so the next scan reuses the previous one's pages instead of faulting in new ones."""
MALLOC_ARENA_MAX = 1
"""dask worker processes (glibc's ``MALLOC_ARENA_MAX``, set before the process starts: the batch's
``LocalCluster`` does): every thread allocates from the main heap. A dask worker runs its tasks
on a thread of its own, whose default arena is an mmap-ed 64 MB heap that is unmapped as soon as
a scan's arrays are freed, whatever the trim threshold: every scan then faulted its arrays in
again (~900 page faults and ~6 ms of system time per full-resolution scan). It cannot be set
once the process has started threads (glibc fixes the arena limit at the second arena)."""


class ExtractionError(CpdError):
    """The extraction cannot start (e.g. a plugin or the template fails to load in the worker)."""


# -- worker side ------------------------------------------------------------------------------

_STATE: dict[str, Any] = {}
_PROGRESS: Any = None  # a multiprocessing queue in a worker, a callable in-process, or None
_IN_WORKER = False
_INIT_ERROR = "_init_error"


def in_worker_process() -> bool:
    """True inside a pool worker (single-threaded), False when jobs run in the caller's process."""
    return _IN_WORKER


def worker_state() -> dict[str, Any]:
    """What the job's ``init`` set up in this process (a dict the job reads)."""
    if _INIT_ERROR in _STATE:
        raise ExtractionError(_STATE[_INIT_ERROR])
    return _STATE


def report_progress(n: int = 1) -> None:
    """Tell the parent that ``n`` more scans are done (a no-op without a listener)."""
    if _PROGRESS is None:
        return
    if callable(_PROGRESS):
        _PROGRESS(n)
    else:
        _PROGRESS.put(n)


def tune_malloc() -> bool:
    """Make glibc's allocator keep a worker's scan-sized buffers for the next scan.

    A scan allocates and frees ~30 MB arrays dozens of times. With glibc's defaults some of them
    are ``mmap``-ed and given back at every ``free`` (every new one then page-faults), and a
    dask.distributed worker starts with ``MALLOC_TRIM_THRESHOLD_=65536`` (its nanny's
    ``pre-spawn-environ``), which also turns off glibc's adaptive threshold: every large array
    is mapped, faulted in and unmapped, ~50-70 ms of system time per full-resolution scan. Sets
    ``M_MMAP_THRESHOLD`` (``MALLOC_MMAP_THRESHOLD``) and ``M_TRIM_THRESHOLD``
    (``MALLOC_TRIM_THRESHOLD``) for this process; values computed are unchanged, only where the
    memory comes from. Called in every worker process (``run_jobs``'s pool, ``start_worker``);
    a dask worker's task thread also needs ``MALLOC_ARENA_MAX`` in its environment.

    Returns:
        True when both were set (glibc), False elsewhere (nothing changed).
    """
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError):  # not glibc (musl, macOS, Windows): nothing to tune
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    m_trim_threshold, m_mmap_threshold = -1, -3  # <malloc.h>
    ok_mmap = mallopt(m_mmap_threshold, MALLOC_MMAP_THRESHOLD) == 1
    ok_trim = mallopt(m_trim_threshold, MALLOC_TRIM_THRESHOLD) == 1
    return ok_mmap and ok_trim


def _start(init: Callable[..., None] | None, initargs: tuple[Any, ...], progress: Any, worker: bool = True) -> None:
    global _PROGRESS, _IN_WORKER
    _STATE.clear()
    _PROGRESS = progress
    _IN_WORKER = worker
    if worker:
        tune_malloc()
    if init is None:
        return
    try:
        init(*initargs)
    except Exception as err:  # noqa: BLE001 - re-raised by every job of this worker
        _STATE.clear()
        _STATE[_INIT_ERROR] = f"worker start-up failed: {type(err).__name__}: {err}"


def start_worker(init: Callable[..., None] | None, initargs: tuple[Any, ...] = ()) -> None:
    """Make this process a worker of another scheduler (a dask.distributed worker runs jobs of
    ``cpd_viewer.line.batch``): ``init(*initargs)`` fills :func:`worker_state`, as in a pool
    worker; an error of ``init`` is raised by every job (``worker_state``). No progress queue."""
    _start(init, initargs, None, worker=True)


def _stop() -> None:
    global _PROGRESS, _IN_WORKER
    cache = _STATE.get("cache")
    if cache is not None and hasattr(cache, "close"):
        cache.close()
    _STATE.clear()
    _PROGRESS = None
    _IN_WORKER = False


def _call(fn: Callable[[Any], Any], job: Any) -> Any:
    worker_state()  # raises the start-up error
    return fn(job)


# -- parent side ------------------------------------------------------------------------------


_ENV_LOCK = threading.Lock()
_ENV_USERS = 0
_ENV_SAVED: dict[str, str | None] = {}


@contextmanager
def single_threaded_children() -> Iterator[None]:
    """Spawned children inherit these: one BLAS/OpenMP/numba thread each.

    Re-entrant across threads (the app may run two pools at once): the first user sets the
    variables, the last one restores what was there before.
    """
    global _ENV_USERS
    with _ENV_LOCK:
        if _ENV_USERS == 0:
            _ENV_SAVED.clear()
            _ENV_SAVED.update({k: os.environ.get(k) for k in THREAD_ENV})
            os.environ.update({k: "1" for k in THREAD_ENV})
        _ENV_USERS += 1
    try:
        yield
    finally:
        with _ENV_LOCK:
            _ENV_USERS -= 1
            if _ENV_USERS == 0:
                for k, v in _ENV_SAVED.items():
                    if v is None:
                        os.environ.pop(k, None)
                    else:
                        os.environ[k] = v


@dataclass
class RunStats:
    """What ``run_jobs`` did."""

    workers: int = 0
    """Processes used (1: in this process)."""
    done: int = 0
    """Jobs that returned."""
    failed: int = 0
    """Jobs that raised (in a worker)."""
    cancelled: int = 0
    """Jobs never started because ``cancel`` was set."""


def run_jobs(
    fn: Callable[[J], R],
    jobs: Iterable[J],
    *,
    workers: int = 2,
    init: Callable[..., None] | None = None,
    initargs: tuple[Any, ...] = (),
    on_result: Callable[[J, R], None] | None = None,
    on_error: Callable[[J, BaseException], None] | None = None,
    on_progress: Callable[[int], None] | None = None,
    cancel: threading.Event | None = None,
) -> RunStats:
    """Run ``fn(job)`` for every job, in worker processes (see the module docstring).

    Args:
        fn: A module-level function (picklable by name); it reads :func:`worker_state`.
        jobs: Picklable job descriptions.
        workers: Processes; ``<= 1`` (or one job) runs in this process.
        init: Module-level function run once per process with ``initargs``; fills ``worker_state()``.
        initargs: Picklable arguments of ``init``.
        on_result: ``(job, result)`` in the parent, in completion order.
        on_error: ``(job, exception)`` for a job that raised in a worker (default: ignored).
        on_progress: Called with counts the jobs report (``report_progress``).
        cancel: When set, jobs not started are dropped.

    Returns:
        Counts; ``workers`` is the number of processes used.

    Raises:
        ExtractionError: In-process only, ``init`` failed.
    """
    todo = list(jobs)
    n_proc = max(1, min(int(workers), len(todo)))
    stats = RunStats(workers=n_proc if todo else 0)
    if not todo:
        return stats

    def cancelled() -> bool:
        return cancel is not None and cancel.is_set()

    if n_proc == 1:
        _start(init, initargs, on_progress, worker=False)
        try:
            worker_state()  # raises ExtractionError when init failed
            for i, job in enumerate(todo):
                if cancelled():
                    stats.cancelled = len(todo) - i
                    break
                result = fn(job)
                stats.done += 1
                if on_result is not None:
                    on_result(job, result)
        finally:
            _stop()
        return stats

    ctx = mp.get_context("spawn")
    progress_q = ctx.Queue() if on_progress is not None else None

    def drain(block: bool) -> None:
        if progress_q is None or on_progress is None:
            return
        while True:
            try:
                k = progress_q.get(timeout=0.2) if block else progress_q.get_nowait()
            except _queue.Empty:
                return
            on_progress(int(k))
            block = False

    with (
        single_threaded_children(),
        ProcessPoolExecutor(
            max_workers=n_proc, mp_context=ctx, initializer=_start, initargs=(init, initargs, progress_q)
        ) as pool,
    ):
        pending: dict[Future[Any], J] = {pool.submit(_call, fn, job): job for job in todo}
        while pending:
            done, _ = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
            drain(block=False)
            for fut in done:
                job = pending.pop(fut)
                if fut.cancelled():
                    stats.cancelled += 1
                    continue
                err = fut.exception()
                if err is not None:
                    stats.failed += 1
                    if on_error is not None:
                        on_error(job, err)
                    continue
                stats.done += 1
                if on_result is not None:
                    on_result(job, fut.result())
            if cancelled():
                for fut in list(pending):
                    if fut.cancel():
                        pending.pop(fut)
                        stats.cancelled += 1
        drain(block=False)
    drain(block=False)
    return stats


# -- cache entries ----------------------------------------------------------------------------


def vector_entry(sha256: str, key: str, vector: Any, diagnostics: Mapping[str, Any] | None = None) -> Any:
    """A feature-cache entry holding a vector (float32 in the cache)."""
    from cpd_viewer.store.features import CacheEntry

    return CacheEntry(sha256, key, np.asarray(vector, np.float64), dict(diagnostics or {}))


def failure_entry(
    sha256: str, key: str, stage: str, message: str = "", diagnostics: Mapping[str, Any] | None = None
) -> Any:
    """A feature-cache failure record: the stage (a pipeline stage, ``load``, a method or feature
    set name) and one line why, cut to ``MESSAGE_CHARS``."""
    from cpd_viewer.store.features import CacheEntry

    return CacheEntry(sha256, key, None, dict(diagnostics or {}), str(stage), (message or str(stage))[:MESSAGE_CHARS])


__all__ = [
    "MALLOC_ARENA_MAX", "MALLOC_MMAP_THRESHOLD", "MALLOC_TRIM_THRESHOLD", "MESSAGE_CHARS", "THREAD_ENV",
    "ExtractionError", "RunStats",
    "failure_entry", "in_worker_process", "report_progress", "run_jobs",
    "single_threaded_children", "start_worker", "tune_malloc", "vector_entry", "worker_state",
]  # fmt: skip
