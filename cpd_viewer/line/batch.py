"""``run_batch``: every scan through the pipeline and the active model on dask.distributed.

::

    parent (this process: the one writer)                   dask workers (LocalCluster or a scheduler)
    items -> put fasteners / inspections
             the cache's contents (both keys) -> every worker, once
             one task per scan  ------------------------>   scan_task(path): hash; in the cache? stop;
                                                            else read, pipeline, feature set -> entries
             a hash only: entries from the cache             (nothing written by workers)
             every ~0.5 s: cache.put_many (one transaction), predict, store rows (one transaction)

* **Scheduler**: dask.distributed: a ``LocalCluster`` of ``workers`` single-threaded processes by
  default, or an existing scheduler (``scheduler="tcp://host:8786"``: workers on many machines
  that read the scan files at the same paths). No scheduler of our own.
* **One writer**: workers never open the workspace's databases; this process writes the feature
  cache and the store, in one transaction each per flush, so SQLite is never a lock fight.
* **Resumable, idempotent by content**: a scan is identified by its SHA-256 (hashed by a
  worker); one whose features are in the cache under the config and the feature set is not
  computed again, only predicted and recorded. A run killed at any point restarts where it
  stopped: what was flushed is kept (the cache and the store are the truth), the rest is done.
* **Failures by stage**: a scan that cannot be read (``load``), a pipeline stage that fails,
  a feature set that cannot be computed, a model that does not take the vector (``model``), a
  worker that crashed (``worker``, not cached: tried again next run): each is a result row with
  its stage and message, never a silent skip.
* **Results**: per scan content and model version in ``scan_estimates`` (angle, uncertainty,
  flags) and ``predictions`` (the app's browser); per inspection the scan of each fastener.
"""

from __future__ import annotations

import importlib.util
import json
import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cpd_viewer.errors import CpdError, ModelError, one_line
from cpd_viewer.extraction import MALLOC_ARENA_MAX
from cpd_viewer.store.line import ScanEstimate

from .items import LineItem

if TYPE_CHECKING:
    from distributed import Client

    from cpd_viewer.store import CacheEntry
    from cpd_viewer.workspace import Workspace

    from .models import BatchModels

FLUSH_SECONDS = 0.5
"""The parent writes what arrived at least this often (and at the end)."""
FLUSH_ROWS = 64
"""... or as soon as this many results wait."""


class BatchError(CpdError):
    """The batch cannot start (no model, no scheduler)."""


def _n_features(entry: CacheEntry) -> int | None:
    """The length of an entry's feature vector (None: it has none)."""
    return None if entry.features is None else len(entry.features)


def state_of(angle_deg: float) -> int:
    """The state 1-7 nearest an estimated angle (0 deg -> 1, 270 deg -> 7; clipped)."""
    return int(np.clip(np.rint(float(angle_deg) / 45.0), 0, 6)) + 1


@dataclass(frozen=True)
class BatchRow:
    """One item's result (what the CSV / Parquet export holds)."""

    item: LineItem
    sha256: str | None
    scan_id: int | None
    estimate: ScanEstimate | None
    computed: bool
    """Features computed in this run (False: from the cache, or the file was unreadable)."""
    failed_stage: str | None = None
    message: str | None = None

    @property
    def ok(self) -> bool:
        """True when the scan has an estimate."""
        return self.estimate is not None and self.estimate.ok


@dataclass
class BatchReport:
    """What ``run_batch`` did."""

    total: int = 0
    """Items."""
    computed: int = 0
    """Scans whose features were computed in this run."""
    cached: int = 0
    """Scans whose features came from the cache (an earlier run, or ``cpd-viewer features``)."""
    failed: int = 0
    """Items without an estimate (any stage)."""
    failed_stages: dict[str, int] = field(default_factory=dict)
    cancelled: int = 0
    """Items not done because the run was cancelled."""
    workers: int = 0
    threads: int = 0
    scheduler: str = ""
    dashboard: str | None = None
    model_version: int = 0
    models: str = ""
    """Which models made the estimates (absolute, relative)."""
    feature_set: str = ""
    config_hash: str = ""
    feature_key: str = ""
    inspections: list[str] = field(default_factory=list)
    seconds: float = 0.0
    """Wall time from the first task submitted to the last result written."""
    startup_seconds: float = 0.0
    """Starting the cluster (or connecting) and setting up the workers."""
    worker_seconds: dict[str, float] = field(default_factory=dict)
    """Task time summed over workers: ``hash`` (cached scans), ``compute`` (wall), ``compute_cpu``."""
    stage_ms: dict[str, float] = field(default_factory=dict)
    """Median per computed scan: load, each pipeline stage, the feature set."""
    write_seconds: float = 0.0
    """Parent time in cache and store writes (incl. prediction)."""
    parent_cpu_seconds: float = 0.0
    """CPU time of this process during the run (writer, client, a LocalCluster's scheduler)."""
    flushes: int = 0
    rows: list[BatchRow] = field(default_factory=list, repr=False)

    @property
    def done(self) -> int:
        """Items with a result row."""
        return len(self.rows)

    @property
    def scans_per_s(self) -> float:
        """Items per second of wall time."""
        return self.done / self.seconds if self.seconds > 0 else 0.0

    def summary(self) -> str:
        """One line for the CLI."""
        stages = ", ".join(f"{n} at {st}" for st, n in sorted(self.failed_stages.items()))
        s = (
            f"{self.done}/{self.total} scans ({self.computed} computed, {self.cached} from the cache, "
            f"{self.failed} failed{' (' + stages + ')' if stages else ''}) in {self.seconds:.1f} s: "
            f"{self.scans_per_s:.2f} scans/s on {self.workers} worker(s); {self.models or self.feature_set}"
        )
        if self.cancelled:
            s += f"; {self.cancelled} not started (cancelled)"
        return s


# -- the dask client ----------------------------------------------------------------------------


def dashboard_available() -> bool:
    """The dask dashboard needs bokeh (not a dependency of cpd_viewer)."""
    return importlib.util.find_spec("bokeh") is not None


LOCAL_WORKER_CONFIG: dict[str, Any] = {
    # no statistical profiler (a thread sampling the running task's stack every 10 ms: ~5-10 ms
    # of a worker's CPU per scan)
    "distributed.worker.profile.enabled": False,
    # no spilling or pausing (a task's result is a few kB, gone to the parent at once), so no
    # worker memory monitor every 100 ms; the nanny still restarts a worker past 95 % memory
    "distributed.worker.memory.target": False,
    "distributed.worker.memory.spill": False,
    "distributed.worker.memory.pause": False,
    # the system monitor (psutil counters, ~1 ms a sample) feeds only the dashboard
    "distributed.admin.system-monitor.interval": "2s",
    "distributed.admin.system-monitor.disk": False,
    # the event-loop health tick (every 20 ms in every process) only warns about blocked loops
    "distributed.admin.tick.interval": "200ms",
    # the parent keeps only a few tasks per worker in flight (run_batch's window): nothing to
    # steal, and the scheduler's balancing pass ran every 100 ms
    "distributed.scheduler.work-stealing": False,
    # the environment a nanny starts its worker with (dask's default sets MALLOC_TRIM_THRESHOLD_,
    # which extraction.tune_malloc overrides anyway): one BLAS/OpenMP thread, and the task thread
    # allocating from the main heap (extraction.MALLOC_ARENA_MAX: its own arena unmapped every
    # scan's arrays again, ~6 ms of system time per full-resolution scan)
    "distributed.nanny.pre-spawn-environ": {
        "MALLOC_ARENA_MAX": MALLOC_ARENA_MAX,
        "OMP_NUM_THREADS": 1,
        "MKL_NUM_THREADS": 1,
        "OPENBLAS_NUM_THREADS": 1,
    },
}
"""dask settings of the batch's ``LocalCluster`` (scheduler, nannies, workers): what costs CPU per
second or per task and does nothing for a batch (an idle cluster of 2 went from ~4.5 % of a core
in the parent and as much in the workers to ~1.5 % and ~1 %)."""


@contextmanager
def dask_client(scheduler: str | None = None, *, workers: int | None = None) -> Iterator[Client]:
    """A ``distributed.Client``: of an existing scheduler, or of a new ``LocalCluster`` of
    ``workers`` single-threaded worker processes (default: one per core), closed at the end.

    Raises:
        BatchError: The scheduler cannot be reached (one line).
    """
    from distributed import Client, LocalCluster

    from cpd_viewer.extraction import single_threaded_children

    if scheduler:
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError) as err:
            raise BatchError(f"dask scheduler {scheduler}: cannot connect ({one_line(err)})") from err
        try:
            yield client
        finally:
            client.close()
        return
    n = int(workers or os.cpu_count() or 1)
    if n < 1:
        raise BatchError(f"--workers must be >= 1, got {n}")
    import dask

    # spawned workers inherit one BLAS/OpenMP/numba thread each
    with single_threaded_children(), dask.config.set(LOCAL_WORKER_CONFIG):
        cluster = LocalCluster(
            n_workers=n,
            threads_per_worker=1,
            processes=True,
            dashboard_address=":0" if dashboard_available() else None,
            silence_logs=logging.ERROR,
        )
    try:
        client = Client(cluster)
        try:
            yield client
        finally:
            client.close()
    finally:
        cluster.close()


# -- the run ------------------------------------------------------------------------------------


@dataclass
class _Done:
    index: int
    sha256: str
    entries: list[CacheEntry]
    computed: bool


def run_batch(
    ws: Workspace,
    items: Sequence[LineItem],
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    client: Client | None = None,
    progress: Callable[[int, int], None] | None = None,
    on_start: Callable[[BatchReport], None] | None = None,
    cancel: threading.Event | None = None,
    flush_seconds: float = FLUSH_SECONDS,
    flush_rows: int = FLUSH_ROWS,
) -> BatchReport:
    """Run every item through the pipeline and the workspace's active model (module docstring).

    Args:
        ws: The workspace (its config, model feature set, active model, cache and store).
        items: The scans (``read_items``; ``workspace_items`` for scans already in the store).
        scheduler: An existing dask scheduler's address (None: a LocalCluster).
        workers: LocalCluster worker processes (default: one per core).
        client: A ``distributed.Client`` to use instead (not closed here).
        progress: Called with (items done, total).
        on_start: Called once the cluster is up (the report has workers and the dashboard link).
        cancel: When set, items not started are left (run again to finish).
        flush_seconds, flush_rows: How often the parent writes.

    Returns:
        Counts, timings and one ``BatchRow`` per item done.

    Raises:
        BatchError: No model can serve the workspace's feature set and config, or no scheduler.
        ModelError: The active model's files are missing or corrupt.
    """
    from cpd_viewer.config import config_to_dict

    from .models import batch_models

    try:
        models = batch_models(ws)
    except ModelError:
        raise
    except CpdError as err:
        raise BatchError(str(err)) from err
    store, cache = ws.store, ws.cache
    h, fk, fs = ws.config_hash, ws.feature_key, ws.model_features
    rep = BatchReport(
        total=len(items),
        model_version=models.version,
        feature_set=fs,
        config_hash=h,
        feature_key=fk,
        models=models.describe(),
    )
    # Fasteners and inspections first (cheap, no file read): the identity of every item.
    inspections: dict[str, LineItem] = {}
    for it in items:
        if it.inspection is not None:
            inspections.setdefault(it.inspection, it)
    with store.transaction():
        fid = store.put_line_fasteners({it.fastener_key: it.position for it in items if it.inspection}.items())
        for iid, first in inspections.items():
            store.put_inspection(iid, inspected_at=first.inspected_at, source=first.source.rsplit(":", 1)[0] or None)
            store.set_inspection_batch(iid, model_version=models.version, config_hash=h, feature_key=fk)
    rep.inspections = list(inspections)
    if not items:
        return rep

    t_start = time.perf_counter()
    with _client_of(client, scheduler, workers) as cl:
        from distributed import as_completed

        from .jobs import ComputeResult, LineWorkerPlugin, compute_scan, scan_task

        cl.register_plugin(
            LineWorkerPlugin(ws.template_dir, json.dumps(config_to_dict(ws.cfg)), fs), name=LineWorkerPlugin.name
        )
        nthreads = cl.nthreads()
        rep.workers, rep.threads = len(nthreads), int(sum(nthreads.values()))
        rep.scheduler = str(cl.scheduler.address) if cl.scheduler is not None else ""
        rep.dashboard = cl.dashboard_link if dashboard_available() else None
        rep.startup_seconds = time.perf_counter() - t_start
        if on_start is not None:
            on_start(rep)
        t0 = time.perf_counter()
        cpu0 = time.process_time()  # this process: the writer, the client and (LocalCluster) the scheduler
        writer = _Writer(ws, items, fid, rep, models)
        todo = deque(range(len(items)))
        inflight: dict[Any, tuple[str, int]] = {}
        ac = as_completed()
        window = max(4, 3 * max(rep.threads, 1))
        last_flush = time.monotonic()

        # What the cache holds under both keys now: a worker does not compute those (one task
        # per scan; the set goes to every worker once).
        known = frozenset({e[0] for e in cache.index(h)} & {e[0] for e in cache.index(fk)})
        known_f = cl.scatter([known], broadcast=True, hash=False)[0]  # a list: the set is one object

        def top_up() -> None:
            while todo and len(inflight) < window and not (cancel is not None and cancel.is_set()):
                i = todo.popleft()
                fut = cl.submit(scan_task, items[i].path, items[i].units, known_f, pure=False, priority=0)
                inflight[fut] = ("scan", i)
                ac.add(fut)

        top_up()
        try:
            for fut in ac:
                kind, i = inflight.pop(fut)
                # one fetch of the result from its worker (every .result() call is a gather)
                res: Any = None if fut.cancelled() or fut.status == "error" else fut.result()
                if fut.cancelled():
                    rep.cancelled += 1
                elif fut.status == "error":
                    writer.fail(i, "worker", f"{type(fut.exception()).__name__}: {one_line(fut.exception())}")
                elif kind == "scan" and isinstance(res, ComputeResult):  # hashed and computed
                    cr = res
                    rep.worker_seconds["compute"] = rep.worker_seconds.get("compute", 0.0) + cr.seconds
                    rep.worker_seconds["compute_cpu"] = rep.worker_seconds.get("compute_cpu", 0.0) + cr.cpu_seconds
                    writer.add(_Done(i, cr.sha256, cr.entries, computed=True))
                elif kind == "scan":  # hashed only: the content is in the cache (or unreadable)
                    hr = res
                    rep.worker_seconds["hash"] = rep.worker_seconds.get("hash", 0.0) + hr.seconds
                    if hr.sha256 is None:
                        writer.fail(i, "load", hr.error or "cannot read")
                    else:
                        entries = writer.cached(hr.sha256)
                        if entries is not None:
                            writer.add(_Done(i, hr.sha256, entries, computed=False))
                        else:
                            c = cl.submit(
                                compute_scan, items[i].path, hr.sha256, items[i].units, pure=False, priority=1
                            )
                            inflight[c] = ("compute", i)
                            ac.add(c)
                else:
                    cr = res
                    rep.worker_seconds["compute"] = rep.worker_seconds.get("compute", 0.0) + cr.seconds
                    writer.add(_Done(i, cr.sha256, cr.entries, computed=True))
                if cancel is not None and cancel.is_set() and todo:
                    rep.cancelled += len(todo)
                    todo.clear()
                if writer.waiting and (
                    len(writer.pending) >= flush_rows or time.monotonic() - last_flush >= flush_seconds or not inflight
                ):
                    writer.flush()
                    last_flush = time.monotonic()
                    if progress is not None:
                        progress(rep.done, rep.total)
                top_up()
        finally:
            writer.flush()  # what arrived is written, even on Ctrl-C
            if progress is not None:
                progress(rep.done, rep.total)
        rep.seconds = time.perf_counter() - t0
        rep.parent_cpu_seconds = time.process_time() - cpu0
    if not rep.cancelled:
        for iid in inspections:
            store.set_inspection_batch(iid, model_version=models.version, config_hash=h, feature_key=fk, finished=True)
    rep.stage_ms = writer.stage_medians()
    return rep


@contextmanager
def _client_of(client: Client | None, scheduler: str | None, workers: int | None) -> Iterator[Client]:
    if client is not None:
        yield client
        return
    with dask_client(scheduler, workers=workers) as c:
        yield c


class _Writer:
    """The parent's side: collects results, writes the cache and the store in groups."""

    def __init__(
        self, ws: Workspace, items: Sequence[LineItem], fid: dict[str, int], rep: BatchReport, models: BatchModels
    ) -> None:
        self.ws, self.items, self.fid, self.rep, self.models = ws, items, fid, rep, models
        self.version = models.version
        self.keys = (ws.config_hash, ws.feature_key)
        self.pending: list[_Done] = []
        self.failures: list[tuple[int, str, str]] = []
        self.root = ws.root
        self.ftype = ws.template.name
        self.timings: dict[str, list[float]] = {}

    @property
    def waiting(self) -> bool:
        return bool(self.pending or self.failures)

    def cached(self, sha: str) -> list[CacheEntry] | None:
        """Both entries of a scan (CPD, feature set) when the cache has them."""
        out = []
        for k in dict.fromkeys(self.keys):
            e = self.ws.cache.get(sha, k)
            if e is None:
                return None
            out.append(e)
        return out

    def add(self, done: _Done) -> None:
        self.pending.append(done)

    def fail(self, index: int, stage: str, message: str) -> None:
        """An item without cache entries: an unreadable file (no content hash) or a crashed task."""
        self.failures.append((index, stage, message))

    def _scan_path(self, path: str) -> str:
        p = Path(path)
        return str(p.relative_to(self.root)) if p.is_relative_to(self.root) else str(p)

    def flush(self) -> None:
        if not self.waiting:
            return
        t0 = time.perf_counter()
        pending, failures = self.pending, self.failures
        self.pending, self.failures = [], []
        ws, rep = self.ws, self.rep
        # 1. the cache (the truth of what was computed), one transaction
        new = [e for d in pending if d.computed for e in d.entries]
        if new:
            ws.cache.put_many(new)
        # 2. the store, one transaction: scans, the inspection's scans, references, estimates
        fk = self.keys[1]
        fs_entry = {d.index: next(e for e in d.entries if e.config_hash == fk) for d in pending}
        store = ws.store
        with store.transaction():
            ids = store.add_scans([{
                "path": self._scan_path(self.items[d.index].path), "sha256": d.sha256,
                "fastener_id": self.items[d.index].fastener_key, "fastener_type": self.ftype,
                "units": None if self.items[d.index].units == "auto" else self.items[d.index].units,
                "n_points": (fs_entry[d.index].diagnostics or {}).get("n_points"),
                "source": f"inspection {self.items[d.index].inspection}" if self.items[d.index].inspection else "batch",
                "meta": self.items[d.index].meta} for d in pending])  # fmt: skip
            sid = {d.index: s for d, s in zip(pending, ids, strict=True)}
            by_ins: dict[str, list[tuple[int, int, str | None]]] = {}
            for d in pending:
                it = self.items[d.index]
                if it.inspection is not None:
                    by_ins.setdefault(it.inspection, []).append(
                        (self.fid[it.fastener_key], sid[d.index], it.scanned_at)
                    )
            for iid, rows in by_ins.items():
                store.put_inspection_scans(iid, rows)
            fids = self._fastener_ids(store, [sid[d.index] for d in pending])
            for d in pending:  # references first: a reference's own relative estimate uses it
                it, e = self.items[d.index], fs_entry[d.index]
                if it.reference and it.reference_angle_deg is not None and fids.get(sid[d.index]):
                    ref = store.set_reference(sid[d.index], it.reference_angle_deg, annotator="batch")
                    if e.ok:
                        self.models.refs[ref.fastener_id] = (ref, np.asarray(e.features, np.float64))
            # predictions of the feature-set vectors, in one call per model
            n_in = self.models.n_features
            ok = [d.index for d in pending if _n_features(fs_entry[d.index]) == n_in]
            X = np.stack([np.asarray(fs_entry[i].features, np.float64) for i in ok]) if ok else np.zeros((0, n_in))
            absolute, relative = self.models.predict(X, [fids.get(sid[i]) for i in ok])
            pred = {i: (a, r) for i, a, r in zip(ok, absolute, relative, strict=True)}
            nflags = dict(zip(ok, self.models.flags(X, [fids.get(sid[i]) for i in ok]), strict=True))
            ests, served = [], []
            for d in pending:
                e = fs_entry[d.index]
                flags = tuple((e.diagnostics or {}).get("flags") or _status_flags(e.diagnostics))
                flags += nflags.get(d.index, ())  # ambiguous / novel against the training set
                est = self._estimate(sid[d.index], e, pred.get(d.index), flags, fids.get(sid[d.index]))
                ests.append(est)
                served_relative = self.models.relative is not None and self.models.relative[0] == self.version
                a, sd = (
                    (est.relative_angle_deg, est.relative_std_deg) if served_relative else (est.angle_deg, est.std_deg)
                )
                if est.ok and a is not None:
                    served.append((sid[d.index], a, sd))
            store.put_scan_estimates(ests)
            store.put_predictions(self.version, served)  # what the app shows: the active model's estimate
            shas = [d.sha256 for d in pending]
            for key in dict.fromkeys(self.keys):
                store.sync_from_cache(ws.cache, key, sha256s=shas)
        # 4. the report
        for d, est in zip(pending, ests, strict=True):
            self._count("computed" if d.computed else "cached", est.failed_stage)
            rep.rows.append(
                BatchRow(self.items[d.index], d.sha256, sid[d.index], est, d.computed, est.failed_stage, est.message)
            )
            if d.computed:
                for k, v in ((fs_entry[d.index].diagnostics or {}).get("timings_ms") or {}).items():
                    self.timings.setdefault(k, []).append(float(v))
        for i, stage, msg in failures:
            self._count("none", stage)
            rep.rows.append(BatchRow(self.items[i], None, None, None, False, stage, msg))
        rep.write_seconds += time.perf_counter() - t0
        rep.flushes += 1

    @staticmethod
    def _fastener_ids(store: Any, scan_ids: list[int]) -> dict[int, str | None]:
        """scan id -> the fastener id the store has for it (references are keyed by it)."""
        out = {}
        for i in dict.fromkeys(scan_ids):
            s = store.get_scan(i)
            out[i] = None if s is None else s.fastener_id
        return out

    def _estimate(
        self, scan_id: int, e: CacheEntry, pred: tuple[Any, Any] | None, flags: tuple[str, ...], fastener_id: str | None
    ) -> ScanEstimate:
        """The row of one scan: the absolute estimate, the relative one beside it, or why none."""
        fk, v = self.keys[1], self.version
        if not e.ok:
            return ScanEstimate(scan_id, v, fk, False, e.failed_stage, e.message, flags=flags)
        if pred is None:
            n = 0 if e.features is None else len(e.features)
            return ScanEstimate(
                scan_id,
                v,
                fk,
                False,
                "model",
                f"model v{v} takes {self.models.n_features} features, the scan has {n}",
                flags=flags,
            )
        absolute, relative = pred
        rel: dict[str, Any] = {}
        if relative is not None and self.models.relative is not None:  # a relative estimate needs a relative model
            rel = {
                "reference_scan_id": relative[2],
                "relative_angle_deg": relative[0],
                "relative_std_deg": relative[1],
                "relative_method": f"{self.models.relative[2]} v{self.models.relative[0]}",
            }
        if absolute is not None:
            return ScanEstimate(scan_id, v, fk, True, angle_deg=absolute[0], std_deg=absolute[1], flags=flags, **rel)
        if relative is not None:  # only a relative model: its estimate is the estimate
            return ScanEstimate(scan_id, v, fk, True, angle_deg=relative[0], std_deg=relative[1], flags=flags, **rel)
        why = (
            f"fastener {fastener_id} has no reference scan with features (mark one: reference=1 with its "
            "reference_angle_deg)"
            if fastener_id
            else "the scan has no fastener id, so no reference"
        )
        return ScanEstimate(scan_id, v, fk, False, "reference", why, flags=flags)

    def _count(self, source: str, failed_stage: str | None) -> None:
        """``source``: 'computed', 'cached' (features from the cache) or 'none' (no entries)."""
        rep = self.rep
        if source == "computed":
            rep.computed += 1
        elif source == "cached":
            rep.cached += 1
        if failed_stage is not None:
            rep.failed += 1
            rep.failed_stages[failed_stage] = rep.failed_stages.get(failed_stage, 0) + 1

    def stage_medians(self) -> dict[str, float]:
        return {k: round(float(np.median(v)), 2) for k, v in self.timings.items() if v}


def _status_flags(diag: dict[str, Any] | None) -> list[str]:
    """Flags of an entry cached without them (by ``cpd-viewer features``): the stages that warned."""
    status = (diag or {}).get("status") or {}
    return [f"{stage}: warn" for stage, s in status.items() if s == "warn"]


__all__ = [
    "FLUSH_ROWS",
    "FLUSH_SECONDS",
    "LOCAL_WORKER_CONFIG",
    "BatchError",
    "BatchReport",
    "BatchRow",
    "dashboard_available",
    "dask_client",
    "run_batch",
    "state_of",
]
