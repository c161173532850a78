"""The batch's tasks on dask.distributed workers: hash a scan, compute one scan's features.

Workers only compute: they read scan files, run the pipeline and the feature set through the
extraction service's per-scan job (``workspace.extraction.scan_outcome``) and return the
outcome with the cache entries; they never open the workspace's databases. The parent process
(``line.batch``) is the one writer of the feature cache and the store.

A worker is set up once by :class:`LineWorkerPlugin` (the template, the pipeline config, the
model's feature set and the cache keys, in ``cpd_viewer.extraction.worker_state``), also on
workers that join later. Each task is a module-level function, so a remote worker needs only
``cpd_viewer`` installed and the scan files at the same paths.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from cpd_viewer.extraction import ExtractionError, start_worker, worker_state

if TYPE_CHECKING:
    from cpd_viewer.store import CacheEntry

try:  # dask is a dependency; the import stays lazy for the rest of the package
    from distributed.diagnostics.plugin import WorkerPlugin as _WorkerPlugin
except ImportError:  # pragma: no cover - only without the declared dependency
    _WorkerPlugin = object  # type: ignore[assignment,misc]


def init_line_worker(template_dir: str | None, cfg_json: str, feature_set: str) -> None:
    """``start_worker`` init: the template, config, feature set and cache keys of this process;
    the normals keep only the config's k neighbours (a batch never re-runs a scan with another k)."""
    from cpd_viewer.core.normals import keep_neighbours
    from cpd_viewer.workspace.extraction import worker_setup

    keep_neighbours(0)
    state = worker_setup(template_dir, cfg_json, feature_set)
    worker_state().update(state, line_setup=(template_dir, cfg_json, feature_set))


class LineWorkerPlugin(_WorkerPlugin):
    """Sets up each dask worker for one batch config (``init_line_worker``).

    Args:
        template_dir: The template (None: the shipped one), a path the worker can read.
        cfg_json: The pipeline config as JSON (``config_to_dict``).
        feature_set: The model's feature set.
    """

    name = "cpd_viewer-line"

    def __init__(self, template_dir: str | None, cfg_json: str, feature_set: str) -> None:
        self.template_dir = template_dir
        self.cfg_json = cfg_json
        self.feature_set = feature_set

    def setup(self, worker: Any = None) -> None:
        """Run on the worker when the plugin is registered or the worker starts. A worker already
        set up for the same config, feature set and template files (every batch registers the
        plugin again on a reused cluster) keeps its state: the template object and what is
        cached per template (the registration model, the plausibility limits) stay warm."""
        import os

        os.environ.setdefault("NUMBA_NUM_THREADS", "1")
        args = (self.template_dir, self.cfg_json, self.feature_set)
        if not _set_up_for(args):
            start_worker(init_line_worker, args)


def _set_up_for(args: tuple[str | None, str, str]) -> bool:
    """True when this process is a line worker set up with ``args`` from the same template files."""
    from cpd_viewer.workspace.settings import template_fingerprint

    try:
        state = worker_state()
    except ExtractionError:  # its set-up failed: try again
        return False
    if state.get("line_setup") != args or "template" not in state:
        return False
    return bool(state["fingerprints"].get(None) == template_fingerprint(args[0]))


@dataclass(frozen=True)
class HashResult:
    """A scan file's content hash, or why it could not be read."""

    path: str
    sha256: str | None
    error: str | None
    seconds: float
    worker_pid: int
    cpu_seconds: float = 0.0
    """CPU time of the task in the worker (its process; independent of other load)."""


@dataclass(frozen=True)
class ComputeResult:
    """One scan computed: the cache entries of its CPD vector and its feature set (float32, as
    the cache keeps them: the vectors travel once, at half the size)."""

    path: str
    sha256: str
    entries: list[CacheEntry]
    seconds: float
    """Wall time of the task in the worker."""
    worker_pid: int
    cpu_seconds: float = 0.0
    """CPU time of the task in the worker (its process; independent of other load)."""


def hash_scan(path: str) -> HashResult:
    """SHA-256 of the scan file (its identity in the cache and the store)."""
    import os

    from cpd_viewer.errors import StoreError
    from cpd_viewer.store import sha256_file

    t0, c0 = time.perf_counter(), time.process_time()
    try:
        sha, err = sha256_file(path), None
    except StoreError as e:
        sha, err = None, str(e)
    return HashResult(path, sha, err, time.perf_counter() - t0, os.getpid(), time.process_time() - c0)


def compute_scan(path: str, sha256: str, units: str) -> ComputeResult:
    """Read the scan, run the pipeline and the feature set; the entries to cache (nothing written).

    Raises:
        ExtractionError: The worker was not set up (no ``LineWorkerPlugin``) or its set-up failed.
    """
    import os

    from cpd_viewer.workspace.extraction import ScanJob, scan_outcome

    if "template" not in worker_state():
        raise ExtractionError("this dask worker was not set up for a cpd_viewer batch (LineWorkerPlugin)")
    t0, c0 = time.perf_counter(), time.process_time()
    _, entries = scan_outcome(ScanJob(-1, sha256, path, units))
    slim = [e if e.features is None else replace(e, features=np.asarray(e.features, np.float32)) for e in entries]
    return ComputeResult(path, sha256, slim, time.perf_counter() - t0, os.getpid(), time.process_time() - c0)


def scan_task(path: str, units: str, known: frozenset[str] | set[str]) -> HashResult | ComputeResult:
    """One task per scan: hash it; a content in ``known`` (cached under both keys when the batch
    started) is not computed (the parent takes its entries from the cache), any other is
    (``compute_scan``). An unreadable file returns the ``HashResult`` with its error."""
    h = hash_scan(path)
    if h.sha256 is None or h.sha256 in known:
        return h
    c = compute_scan(path, h.sha256, units)
    return ComputeResult(
        c.path, c.sha256, c.entries, c.seconds + h.seconds, c.worker_pid, c.cpu_seconds + h.cpu_seconds
    )


__all__ = [
    "ComputeResult",
    "HashResult",
    "LineWorkerPlugin",
    "compute_scan",
    "hash_scan",
    "init_line_worker",
    "scan_task",
]
