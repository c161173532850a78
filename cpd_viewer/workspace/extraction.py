"""The workspace's features: the CPD vector and the model's feature set of every scan, cached.

Each run of the pipeline on a scan caches two entries in the workspace's ``FeatureCache``: the
CPD vector under the pipeline config hash and the model's feature set under ``feature_key``
(one entry when the set is 'cpd'). A scan whose feature set cannot be computed is cached as a
failure (stage = the pipeline stage, ``load``, or the feature set's name), never a zero vector.
Batches run through the one extraction service (``cpd_viewer.extraction.run_jobs``: worker
processes that write the cache themselves); afterwards the labels database's mirror of the
cache (feature index, stage status) is brought up to date by ``LabelStore.sync_from_cache``,
its one writer.

The functions take the pieces they need (store, cache, config, feature set, template), not a
``Workspace``.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from cpd_viewer.config import (
    PipelineConfig,
    config_from_dict,
    config_hash,
    config_to_dict,
)
from cpd_viewer.errors import ScanLoadError
from cpd_viewer.extraction import (
    failure_entry,
    report_progress,
    run_jobs,
    vector_entry,
    worker_state,
)

from .settings import feature_key

if TYPE_CHECKING:
    from cpd_viewer.pipeline import PipelineResult
    from cpd_viewer.store import CacheEntry, FeatureCache, LabelStore
    from cpd_viewer.template import Template


@dataclass(frozen=True)
class FeatureOutcome:
    """One scan's vector of one feature set, or why there is none."""

    vector: np.ndarray | None
    stage: str | None = None
    """The pipeline stage that failed, or the feature set's name when only the set failed."""
    message: str | None = None

    @property
    def ok(self) -> bool:
        """True when there is a vector."""
        return self.vector is not None


@dataclass
class FeaturesReport:
    """What ``compute_features`` did, counted for the model's feature set."""

    computed: int = 0
    """Scans whose vector was computed now."""
    failed: int = 0
    """Scans recorded as failures now (pipeline or feature set)."""
    cached: int = 0
    """Scans that had both entries already (vector or failure)."""
    errors: list[str] = field(default_factory=list)
    failed_stages: dict[str, int] = field(default_factory=dict)
    """Failures of this run per stage (a pipeline stage, or the feature set's name)."""


def feature_set_outcome(result: PipelineResult, template: Template, feature_set: str) -> FeatureOutcome:
    """The feature set's vector of a pipeline result (``cpd_viewer.featuresets``), failures named."""
    from cpd_viewer.featuresets import FeatureSetError, feature_vector

    if not result.ok:
        return FeatureOutcome(None, result.failed_stage or "unknown", result.error or "")
    try:
        return FeatureOutcome(np.asarray(feature_vector(feature_set, result, template), np.float64))
    except FeatureSetError as err:
        return FeatureOutcome(None, feature_set, str(err))
    except (ValueError, np.linalg.LinAlgError) as err:  # a degenerate scan must not stop a batch
        return FeatureOutcome(None, feature_set, f"{type(err).__name__}: {err}")


def small_summary(res: PipelineResult, template_fingerprint: str | None = None) -> dict[str, Any]:
    """The diagnostics stored beside a cache entry: stage status, registration fit, rod points,
    and the template (name, and version: its files' fingerprint) the features came from."""
    out: dict[str, Any] = {"status": res.stage_status(), "template": res.template_name}
    if template_fingerprint is not None:
        out["template_fingerprint"] = template_fingerprint
    if res.registration is not None:
        out["fitness"] = float(res.registration.fitness)
        out["rmse_mm"] = float(res.registration.rmse) if math.isfinite(res.registration.rmse) else None
    if res.crop is not None:
        out["rod_points"] = int(len(res.crop.rod_points))
    return out


def cache_entries(
    sha: str, keys: tuple[str, str], outcomes: tuple[FeatureOutcome, FeatureOutcome], summary: dict[str, Any]
) -> list[CacheEntry]:
    """Cache entries of one scan: the CPD vector and the feature set's (one when they share a key)."""
    out = []
    for key, o in dict(zip(keys, outcomes, strict=True)).items():
        if o.ok:
            out.append(vector_entry(sha, key, np.asarray(o.vector, np.float32), summary))
        else:
            out.append(failure_entry(sha, key, o.stage or "unknown", o.message or "", summary))
    return out


# -- the job the extraction service runs, one per scan ------------------------------------------


@dataclass(frozen=True)
class ScanJob:
    """One scan to extract."""

    scan_id: int
    sha256: str
    path: str
    units: str
    fastener_type: str | None = None
    """Its type (``init_scan_worker``'s ``templates``); None: the default template."""


@dataclass(frozen=True)
class ScanOutcome:
    """What a ``ScanJob`` cached: the CPD vector's and the feature set's outcomes."""

    scan_id: int
    cpd: FeatureOutcome
    features: FeatureOutcome


def worker_setup(
    template_dir: str | None, cfg_json: str, feature_set: str, type_dirs: dict[str, str] | None = None
) -> dict[str, Any]:
    """The state an extraction worker process starts from (``worker_state().update(...)``): the
    default template, the config, its cache keys (CPD, feature set), the template directories per
    fastener type (loaded on first use into ``type_templates``) and the templates' fingerprints."""
    from cpd_viewer.template import load_template

    from .settings import template_fingerprint

    cfg = config_from_dict(json.loads(cfg_json))
    h = config_hash(cfg)
    return {
        "template": load_template(template_dir),
        "cfg": cfg,
        "feature_set": feature_set,
        "keys": (h, feature_key(h, feature_set)),
        "type_dirs": dict(type_dirs or {}),
        "type_templates": {},
        "fingerprints": {None: template_fingerprint(template_dir)},
    }


def init_scan_worker(
    template_dir: str | None, cfg_json: str, feature_set: str, cache_root: str, templates_json: str = "{}"
) -> None:
    """``run_jobs`` init: the templates (the default one, and per fastener type, loaded on first
    use), config, keys and cache of this process."""
    from cpd_viewer.store import FeatureCache

    state = worker_setup(template_dir, cfg_json, feature_set, json.loads(templates_json))
    worker_state().update(state, cache=FeatureCache(cache_root))


def _job_template(state: dict[str, Any], fastener_type: str | None) -> tuple[Any, str | None]:
    """The template of a job's fastener type in this worker, and its fingerprint."""
    from cpd_viewer.template import load_template

    from .settings import template_fingerprint

    dirs = state.get("type_dirs") or {}
    if fastener_type is None or fastener_type not in dirs:
        return state["template"], state["fingerprints"][None]
    if fastener_type not in state["type_templates"]:
        state["type_templates"][fastener_type] = load_template(dirs[fastener_type])
        state["fingerprints"][fastener_type] = template_fingerprint(dirs[fastener_type])
    return state["type_templates"][fastener_type], state["fingerprints"][fastener_type]


def scan_outcome(job: ScanJob) -> tuple[ScanOutcome, list[CacheEntry]]:
    """Load one scan, run the pipeline and the feature set: the outcome and the cache entries
    to write, nothing written (``worker_state()``: template, cfg, feature_set, keys).

    The entries' diagnostics hold ``small_summary``, the scan's point count (``n_points``), the
    time of the read, each pipeline stage and the feature set (``timings_ms``) and, when the
    feature set has a value, the warnings it carries (``flags``, ``featuresets.feature_flags``):
    what a batch records beside a prediction.
    """
    from cpd_viewer.io import load_scan
    from cpd_viewer.pipeline import run_pipeline

    state = worker_state()
    fs, keys = state["feature_set"], state["keys"]
    template, fp = _job_template(state, job.fastener_type)
    summary: dict[str, Any] = {}
    t0 = time.perf_counter()
    try:
        scan = load_scan(job.path, units=job.units)
    except ScanLoadError as err:
        cpd = out = FeatureOutcome(None, "load", str(err))
    else:
        t1 = time.perf_counter()
        res = run_pipeline(scan, template, state["cfg"])
        t2 = time.perf_counter()
        cpd = feature_set_outcome(res, template, "cpd")
        out = cpd if fs == "cpd" else feature_set_outcome(res, template, fs)
        summary = small_summary(res, fp)
        summary["n_points"] = int(scan.n_points)
        if out.ok:
            summary["flags"] = list(_flags(fs, res, template))
        ms = {
            "load": (t1 - t0) * 1e3,
            **{k: v for k, v in res.timings_ms.items() if k != "total"},
            "feature_set": (time.perf_counter() - t2) * 1e3,
        }
        summary["timings_ms"] = {k: round(float(v), 2) for k, v in ms.items()}
    return ScanOutcome(job.scan_id, cpd, out), cache_entries(job.sha256, keys, (cpd, out), summary)


def _flags(feature_set: str, result: PipelineResult, template: Template) -> tuple[str, ...]:
    from cpd_viewer.featuresets import feature_flags

    try:
        return feature_flags(feature_set, result, template)
    except (ValueError, np.linalg.LinAlgError) as err:  # a flag that cannot be computed is a flag
        return (f"flags: {type(err).__name__}: {err}",)


def extract_scan(job: ScanJob) -> ScanOutcome:
    """Load one scan, run the pipeline, cache the CPD vector and the feature set (one transaction)."""
    outcome, entries = scan_outcome(job)
    worker_state()["cache"].put_many(entries)
    report_progress(1)
    return outcome


def compute_features(
    store: LabelStore,
    cache: FeatureCache,
    *,
    cfg: PipelineConfig,
    feature_set: str,
    template_dir: str | None,
    scan_ids: Sequence[int] | None = None,
    workers: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    cancel: threading.Event | None = None,
    templates: dict[str, str | None] | None = None,
    default_type: str | None = None,
) -> FeaturesReport:
    """Features (via the cache) for the given scans (default: all), missing ones computed.

    With ``templates`` (fastener type -> template directory), each scan runs with its own
    type's template, and a cached entry computed with another version of that template (its
    recorded fingerprint differs) is computed again.

    Args:
        store: The labels database (scans, and the mirror ``sync_from_cache`` updates).
        cache: The feature cache the workers write.
        cfg: The pipeline config.
        feature_set: The model's feature set.
        template_dir: The template (None: the shipped one).
        scan_ids: Which scans (default: all).
        workers: Processes (default: both cores, ``min(2, os.cpu_count())``); 1 runs in-process.
        progress: Called with (done, total).
        cancel: When set, scans not started are left for later.
        templates: Fastener type -> template directory (None: one template for every scan).
        default_type: The type of scans that record none (a key of ``templates``).

    Returns:
        Counts for the model's feature set, failures per stage, unexpected errors (not cached).
    """
    h = config_hash(cfg)
    fk = feature_key(h, feature_set)
    ids = list(scan_ids) if scan_ids is not None else store.scan_ids("all")
    recs = {i: r for i, r in ((i, store.get_scan(i)) for i in ids) if r is not None}
    shas = [r.sha256 for r in recs.values()]
    missing = set(cache.missing(shas, h)) | set(cache.missing(shas, fk))
    types: dict[int, str | None] = {}
    if templates:
        from .settings import template_fingerprint

        fps: dict[str | None, str | None] = {t: template_fingerprint(d) for t, d in templates.items()}
        types = {i: (r.fastener_type if r.fastener_type in templates else default_type) for i, r in recs.items()}
        entries = cache.get_many(shas, h)
        for i, r in recs.items():  # features of another version of the scan's template: stale
            e = entries.get(r.sha256)
            recorded = None if e is None else (e.diagnostics or {}).get("template_fingerprint")
            if recorded is not None and recorded != fps.get(types[i]):
                missing.add(r.sha256)
    jobs = [
        ScanJob(
            i,
            r.sha256,
            str(store.resolve(r.path)),
            r.units or "auto",
            None if types.get(i) == default_type else types.get(i),
        )
        for i, r in recs.items()
        if r.sha256 in missing
    ]
    rep = FeaturesReport(cached=len(recs) - len(jobs))
    total = len(jobs)
    if progress:
        progress(0, total)

    def take(job: ScanJob, out: ScanOutcome) -> None:
        if out.features.ok:
            rep.computed += 1
        else:
            stage = out.features.stage or "unknown"
            rep.failed += 1
            rep.failed_stages[stage] = rep.failed_stages.get(stage, 0) + 1
        if progress:
            progress(rep.computed + rep.failed, total)

    def crashed(job: ScanJob, err: BaseException) -> None:  # a crashed worker is one failed scan
        rep.errors.append(f"scan {job.scan_id}: {type(err).__name__}: {err}")

    if jobs:
        run_jobs(
            extract_scan,
            jobs,
            workers=workers or min(2, os.cpu_count() or 1),
            init=init_scan_worker,
            initargs=(
                template_dir,
                json.dumps(config_to_dict(cfg)),
                feature_set,
                str(cache.root),
                json.dumps({t: d for t, d in (templates or {}).items() if t != default_type}),
            ),
            on_result=take,
            on_error=crashed,
            cancel=cancel,
        )
    for key in dict.fromkeys((h, fk)):
        store.sync_from_cache(cache, key)
    return rep


def record_result(
    store: LabelStore,
    cache: FeatureCache,
    template: Template,
    scan_id: int,
    result: PipelineResult,
    *,
    feature_set: str,
    outcome: FeatureOutcome | None = None,
    template_fingerprint: str | None = None,
) -> bool:
    """Cache a pipeline result computed elsewhere (the app's live run) and mirror it in the store.

    Args:
        outcome: The feature set's vector of ``result`` when the caller has it; computed when None.
        template_fingerprint: The version of ``template`` (recorded with the entry).

    Returns:
        False when the scan is not in the store (nothing written).
    """
    s = store.get_scan(scan_id)
    if s is None:
        return False
    keys = (result.config_hash, feature_key(result.config_hash, feature_set))
    cpd = feature_set_outcome(result, template, "cpd")
    if outcome is None:
        outcome = cpd if feature_set == "cpd" else feature_set_outcome(result, template, feature_set)
    cache.put_many(cache_entries(s.sha256, keys, (cpd, outcome), small_summary(result, template_fingerprint)))
    for key in dict.fromkeys(keys):
        store.sync_from_cache(cache, key, sha256s=[s.sha256])
    return True


__all__ = [
    "FeatureOutcome", "FeaturesReport", "ScanJob", "ScanOutcome", "cache_entries", "compute_features",
    "extract_scan", "feature_set_outcome", "init_scan_worker", "record_result", "scan_outcome", "small_summary",
]  # fmt: skip
