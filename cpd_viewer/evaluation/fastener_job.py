"""The evaluation's extraction job: one fastener, run by ``cpd_viewer.extraction.run_jobs``.

The worker processes the fastener's reference scan first, builds each method's reference
object once, then the fastener's other scans; for each scan it runs the pipeline once per
distinct config (later configs reuse the first run's early stages) and caches every missing
(method, config) vector or failure, plus the scan's index entry, in one transaction.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cpd_viewer.config import PipelineConfig, config_from_dict, config_to_dict
from cpd_viewer.errors import ScanLoadError
from cpd_viewer.evaluation.datasets import SYNTH_TRUTH_KEY, Dataset, ScanItem
from cpd_viewer.evaluation.methods import FeatureError, get_method, load_plugins
from cpd_viewer.extraction import (
    failure_entry,
    in_worker_process,
    report_progress,
    vector_entry,
    worker_state,
)

INDEX_CONFIG = "eval-index/1"
"""``config_hash`` of the scan index entries in the cache."""


def extraction_config(cfg: PipelineConfig) -> dict[str, Any]:
    """The config dict that determines cached vectors: everything but ``features`` (p)."""
    d = config_to_dict(cfg)
    d.pop("features", None)
    return d


def pair_sha(scan_sha: str, ref_sha: str) -> str:
    """Entry key of a reference-based feature: sha256 over both scans' hashes."""
    return hashlib.sha256(f"{scan_sha}|ref|{ref_sha}".encode()).hexdigest()


def init_worker(dataset: Dataset, template_dir: str | None, cache_root: str, plugins: list[str]) -> None:
    """``run_jobs`` init: plugins, the template, the cache and the dataset of this process."""
    from cpd_viewer.store.features import FeatureCache
    from cpd_viewer.synth import camera
    from cpd_viewer.template import load_template

    camera.RAYCAST_THREADS = 1 if in_worker_process() else 0
    load_plugins(plugins)
    worker_state().update(dataset=dataset, template=load_template(template_dir), cache=FeatureCache(cache_root))


@dataclass
class FastenerTask:
    """One job: the scans of one fastener still missing an entry."""

    fastener: str
    todo: list[int]
    ref: int | None
    specs: list[tuple[str, dict[str, Any], str]]
    """(method, pipeline config dict, cache config key)."""


@dataclass
class FastenerOutcome:
    """What one job did."""

    fastener: str
    loaded: int = 0
    cached: int = 0
    computed: int = 0
    failed: int = 0
    errors: list[str] = field(default_factory=list)
    timings: dict[str, list[float]] = field(default_factory=dict)


def _put_entry(
    entries: list,
    sha: str,
    key: str,
    vec: Any = None,
    *,
    stage: str | None = None,
    message: str = "",
    diagnostics: dict | None = None,
) -> None:
    if stage is None:
        entries.append(vector_entry(sha, key, vec, diagnostics))
    else:
        entries.append(failure_entry(sha, key, stage, message, diagnostics))


def scan_flags(method: Any, result: Any, template: Any) -> list[str]:
    """The warnings a method's value for this scan carries (``featuresets.feature_flags``)."""
    from cpd_viewer.featuresets import feature_flags

    return list(feature_flags("gap-plus" if method.uses_descriptors else "cpd", result, template))


def run_fastener(task: FastenerTask) -> FastenerOutcome:
    """Cache what is missing for one fastener (in a worker); see the module docstring."""
    from cpd_viewer.pipeline import run_pipeline

    state = worker_state()
    ds: Dataset = state["dataset"]
    tpl = state["template"]
    cache = state["cache"]
    out = FastenerOutcome(task.fastener)
    specs = [(get_method(m), config_from_dict(c), key) for m, c, key in task.specs]
    cfg_ids: dict[str, PipelineConfig] = {}
    for _, cfg, _ in specs:  # distinct pipeline runs (p does not matter: features are resampled later)
        cfg_ids.setdefault(json.dumps(extraction_config(cfg), sort_keys=True), cfg)

    def tick(name: str, t0: float) -> float:
        t1 = time.perf_counter()
        out.timings.setdefault(name, []).append(t1 - t0)
        return t1

    def run_all(scan: Any, wanted: set[str]) -> dict[str, Any]:
        res: dict[str, Any] = {}
        first = None
        for cid, cfg in cfg_ids.items():
            if cid in wanted:
                r = run_pipeline(scan, tpl, cfg, previous=first)
                first = first or r
                res[cid] = r
        return res

    def cid_of(cfg: PipelineConfig) -> str:
        return json.dumps(extraction_config(cfg), sort_keys=True)

    def index_of(item: ScanItem) -> str:  # the cache-index key of a scan (every dataset a job runs on has one)
        key = ds.index_key(item)
        if key is None:
            raise RuntimeError(f"{type(ds).__name__} has no cache index")
        return key

    # The fastener's reference scan, first.
    ref_sha: str | None = None
    ref_scan = None
    ref_truth: dict[str, Any] = {}
    ref_synth: Any = None
    ref_objs: dict[tuple[str, str], Any] = {}
    ref_errs: dict[tuple[str, str], str] = {}
    ref_specs = [s for s in specs if s[0].needs_reference]
    if ref_specs and task.ref is not None:
        item = ds.items[task.ref]
        t0 = time.perf_counter()
        try:
            ref_scan, ref_sha, ref_truth = ds.load(item)
        except ScanLoadError as err:
            for m, cfg, _ in ref_specs:
                ref_errs[(m.name, cid_of(cfg))] = f"reference scan {item.scan_id}: load: {err}"
        else:
            t0 = tick("load", t0)
            ref_synth = ref_truth.pop(SYNTH_TRUTH_KEY, None)
            results = run_all(ref_scan, {cid_of(cfg) for m, cfg, _ in ref_specs if not m.truth})
            t0 = tick("pipeline", t0)
            for m, cfg, _ in ref_specs:
                k = (m.name, cid_of(cfg))
                if m.truth:
                    if ref_synth is None:
                        ref_errs[k] = f"reference scan {item.scan_id}: no synthetic truth"
                        continue
                    try:
                        ref_objs[k] = m.reference(ref_synth, tpl)  # type: ignore[misc]
                    except FeatureError as err:
                        ref_errs[k] = f"reference scan {item.scan_id}: {m.name}: {err}"
                    continue
                r = results[cid_of(cfg)]
                if m.fails_with(r.failed_stage):
                    ref_errs[k] = f"reference scan {item.scan_id}: {r.failed_stage} failed: {r.error}"
                    continue
                try:
                    ref_objs[k] = m.reference(r, tpl)  # type: ignore[misc]
                except FeatureError as err:
                    ref_errs[k] = f"reference scan {item.scan_id}: {m.name}: {err}"

    for i in task.todo:
        item = ds.items[i]
        t0 = time.perf_counter()
        try:
            if i == task.ref and ref_scan is not None:
                scan, sha, truth = ref_scan, ref_sha, {**ref_truth, SYNTH_TRUTH_KEY: ref_synth}
            else:
                scan, sha, truth = ds.load(item)
        except ScanLoadError as err:
            from cpd_viewer.store.features import sha256_file

            if item.path is None:
                raise
            sha = sha256_file(item.path)
            entries: list = []
            for m, _cfg, key in specs:
                if not m.needs_reference:
                    _put_entry(entries, sha, key, stage="load", message=str(err))
                elif ref_sha is not None:
                    _put_entry(entries, pair_sha(sha, ref_sha), key, stage="load", message=str(err))
            _put_entry(entries, index_of(item), INDEX_CONFIG, [1.0], diagnostics={"sha256": sha, "truth": {}})
            cache.put_many(entries)
            out.failed += len(entries) - 1
            report_progress(1)
            continue
        out.loaded += 1
        t0 = tick("load", t0)
        assert sha is not None
        truth = dict(truth)
        synth = truth.pop(SYNTH_TRUTH_KEY, None)
        # what is missing for this scan
        todo_specs = []
        for m, cfg, key in specs:
            if m.needs_reference:
                if ref_sha is None:
                    continue  # no reference: reported by the parent, nothing to cache
                esha = pair_sha(sha, ref_sha)
            else:
                esha = sha
            if (esha, key) not in cache:
                todo_specs.append((m, cfg, key, esha))
            else:
                out.cached += 1
        entries = []
        if todo_specs:
            results = run_all(scan, {cid_of(cfg) for m, cfg, _, _ in todo_specs if not m.truth})
            t0 = tick("pipeline", t0)
            for m, cfg, key, esha in todo_specs:
                if m.needs_reference and i == task.ref:
                    # the reference itself is no test of a comparison with it: excluded from scoring
                    _put_entry(entries, esha, key, stage="reference", message="the fastener's reference scan itself")
                    out.failed += 1
                    continue
                if m.truth:
                    if m.needs_reference and (m.name, cid_of(cfg)) in ref_errs:
                        _put_entry(entries, esha, key, stage="reference", message=ref_errs[(m.name, cid_of(cfg))])
                        out.failed += 1
                    elif synth is None:
                        _put_entry(entries, esha, key, stage="truth", message="no synthetic truth for this scan")
                        out.failed += 1
                    else:
                        try:
                            vec = np.asarray(m.feature(synth, ref_objs.get((m.name, cid_of(cfg))), tpl), np.float64)
                            _put_entry(entries, esha, key, vec)
                            out.computed += 1
                        except FeatureError as err:
                            _put_entry(entries, esha, key, stage=m.name, message=str(err))
                            out.failed += 1
                    t0 = tick(m.name, t0)
                    continue
                r = results[cid_of(cfg)]
                diag = {"failed_stage": r.failed_stage} if r.failed_stage else {}
                if m.fails_with(r.failed_stage):
                    _put_entry(entries, esha, key, stage=str(r.failed_stage), message=str(r.error), diagnostics=diag)
                    out.failed += 1
                    continue
                if m.needs_reference and (m.name, cid_of(cfg)) in ref_errs:
                    _put_entry(entries, esha, key, stage="reference", message=ref_errs[(m.name, cid_of(cfg))])
                    out.failed += 1
                    continue
                try:
                    vec = np.asarray(m.feature(r, ref_objs.get((m.name, cid_of(cfg))), tpl), dtype=np.float64)
                    if vec.ndim != 1 or vec.size == 0 or not np.isfinite(vec).all():
                        raise FeatureError(f"feature is not a finite non-empty vector (shape {vec.shape})")
                except FeatureError as err:
                    _put_entry(entries, esha, key, stage=m.name, message=str(err))
                    out.failed += 1
                except Exception as err:  # noqa: BLE001 - reported, not cached, retried next run
                    out.errors.append(f"{item.scan_id}: {m.name}: {type(err).__name__}: {err}")
                else:
                    flags = scan_flags(m, r, tpl)
                    _put_entry(entries, esha, key, vec, diagnostics={"flags": flags} if flags else None)
                    out.computed += 1
                t0 = tick(m.name, t0)
        _put_entry(entries, index_of(item), INDEX_CONFIG, [1.0], diagnostics={"sha256": sha, "truth": truth})
        cache.put_many(entries)
        report_progress(1)
    return out


__all__ = [
    "INDEX_CONFIG",
    "FastenerOutcome",
    "FastenerTask",
    "extraction_config",
    "init_worker",
    "pair_sha",
    "run_fastener",
]
