"""Dataset-scale feature extraction: per fastener, on both cores, through the feature cache.

``extract_features(dataset, specs, cache)`` makes sure every (scan, method, pipeline config)
has a cache entry (a feature vector or a failure record) and returns them as a
:class:`FeatureTable`. Only missing entries are computed: re-evaluating never recomputes what
the cache has.

* **One task = one fastener.** Baselines compare each scan with the same fastener's fully-loose
  reference scan (``Dataset.reference``); the worker processes that scan first, builds each
  method's reference object once, then the fastener's other scans. A worker keeps one fastener
  at a time (virtual scans: its synthetic geometry).
* **Processes**: ``cpd_viewer.extraction.run_jobs``, the service the workspace uses too: a
  ``spawn`` pool of ``workers`` processes (default 2, both cores), each single-threaded
  (``OMP_NUM_THREADS=1`` ..., the ray caster's ``RAYCAST_THREADS=1``). Workers write their
  entries to the cache themselves, one transaction per scan, so an interrupted run keeps
  everything finished. The job itself is ``fastener_job.run_fastener``.
* **Keys**: ``FeatureCache`` entries ``(sha256, config_hash)``. ``sha256`` is the scan's content
  hash (the file, or the generated array: ``datasets.array_sha256``); for reference-based
  methods it is ``sha256(scan sha256 | reference sha256)``, so a different reference never
  serves a stale value. ``config_hash`` is ``spec_key(method, cfg)``: the method's name and
  version, the pipeline config without its ``features`` section (``cpd`` caches the whole
  sorted distance profile; any p is resampled from it), a fingerprint of the
  ``cpd_viewer.core`` / ``pipeline`` / ``config`` sources and of the template files.
* **Index**: virtual scans are only known by their protocol step until generated; an index
  entry (config ``INDEX_CONFIG``, sha256 = ``Dataset.index_key(item)``, diagnostics
  ``{"sha256": ..., "truth": {...}}``) remembers each scan's content hash and truth, so a
  second run needs neither the generator nor the files. Files are indexed by (path, size,
  mtime).
* **Failures** are cache entries too (``put_failure``: the failed pipeline stage, ``reference``
  when the fastener's reference scan failed, ``load``, or the method's name when its feature
  raised ``FeatureError``); they are excluded from regression and reported, never zeros.
  Unexpected exceptions are reported as errors and *not* cached (retried next run).
* **Deterministic**: a scan's features depend only on its content, the config and the code,
  never on the number of workers or the order of completion.
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cpd_viewer.config import PipelineConfig, config_to_dict
from cpd_viewer.evaluation.datasets import Dataset, ScanItem
from cpd_viewer.evaluation.fastener_job import (
    INDEX_CONFIG,
    FastenerOutcome,
    FastenerTask,
    extraction_config,
    init_worker,
    pair_sha,
    run_fastener,
)
from cpd_viewer.evaluation.methods import Method, get_method, plugin_modules
from cpd_viewer.extraction import THREAD_ENV as THREAD_ENV
from cpd_viewer.extraction import ExtractionError as ExtractionError
from cpd_viewer.extraction import run_jobs
from cpd_viewer.provenance import feature_code_fingerprint


@dataclass(frozen=True)
class FeatureSpec:
    """One cached quantity per scan: a method under a pipeline config."""

    method: str
    cfg: PipelineConfig

    @property
    def label(self) -> str:
        """``method`` or ``method[k=..]`` style name for reports (k shown when not 16)."""
        return self.method if self.cfg.normals.k == 16 else f"{self.method}[k={self.cfg.normals.k}]"


def template_fingerprint(template: Any) -> str:
    """16 hex digits over a template's files (its definition and part points)."""
    h = hashlib.sha256(template.name.encode())
    root = getattr(template, "path", None)
    if root is not None and Path(root).is_dir():
        for f in sorted(Path(root).iterdir()):
            if f.is_file() and (f.suffix in (".json", ".ply")):
                h.update(f.name.encode())
                h.update(f.read_bytes())
    else:
        h.update(json.dumps(template.to_json(), sort_keys=True).encode())
    return h.hexdigest()[:16]


def code_fingerprint() -> str:
    """Fingerprint of the sources a feature depends on (``provenance.FEATURE_CODE_MODULES``)."""
    return feature_code_fingerprint()


def spec_key(spec: FeatureSpec, code: str, template_fp: str) -> str:
    """The cache ``config_hash`` of a spec (see the module docstring)."""
    m = get_method(spec.method)
    blob = json.dumps(
        {
            "method": m.name,
            "version": m.version,
            "pipeline": extraction_config(spec.cfg),
            "code": code,
            "template": template_fp,
        },
        sort_keys=True,
    )
    return f"eval/{m.name}/v{m.version}/{hashlib.sha256(blob.encode()).hexdigest()[:16]}"


# -- results --------------------------------------------------------------------------------------


@dataclass
class FailureSummary:
    """Scans one spec could not use."""

    count: int = 0
    by_stage: dict[str, int] = field(default_factory=dict)
    examples: list[str] = field(default_factory=list)
    """The first few ``scan_id: stage: message`` lines."""

    def to_dict(self) -> dict[str, Any]:
        """The JSON form (``extraction.failures[spec]``)."""
        return {"count": self.count, "by_stage": dict(self.by_stage), "examples": list(self.examples)}


@dataclass
class ExtractionReport:
    """What an extraction did (the counts tests and reports use)."""

    n_scans: int = 0
    n_entries: int = 0
    """Scans x specs."""
    cached: int = 0
    """Entries already in the cache (found from the index, or by content hash after loading)."""
    computed: int = 0
    """Entries computed now with features."""
    failed_now: int = 0
    """Failure records written now."""
    scans_loaded: int = 0
    """Scans generated or read now (0 when everything was cached)."""
    errors: list[str] = field(default_factory=list)
    """Unexpected exceptions (not cached; those scans are excluded and retried next time)."""
    seconds: float = 0.0
    workers: int = 0
    timings_s: dict[str, float] = field(default_factory=dict)
    """Median seconds per loaded scan: 'load' (generate or read), 'pipeline', each method."""
    failures: dict[str, FailureSummary] = field(default_factory=dict)
    """Spec label -> failures (cached ones included)."""

    def to_dict(self) -> dict[str, Any]:
        """The JSON form (the evaluation's ``extraction`` block)."""
        return {
            "n_scans": self.n_scans,
            "n_entries": self.n_entries,
            "cached": self.cached,
            "computed": self.computed,
            "failed_now": self.failed_now,
            "scans_loaded": self.scans_loaded,
            "errors": list(self.errors[:20]),
            "n_errors": len(self.errors),
            "seconds": round(self.seconds, 3),
            "workers": self.workers,
            "timings_s": {k: round(v, 4) for k, v in self.timings_s.items()},
            "failures": {k: v.to_dict() for k, v in self.failures.items()},
        }


@dataclass
class FeatureTable:
    """Cached vectors of every (spec, scan) of a dataset, in ``dataset.items`` order."""

    dataset: Dataset
    specs: list[FeatureSpec]
    sha256: list[str | None]
    truth: list[dict[str, float]]
    """Per scan: the dataset's truth merged with what generation reported (virtual scans)."""
    vectors: dict[FeatureSpec, list[np.ndarray | None]]
    failures: dict[FeatureSpec, dict[int, tuple[str, str]]]
    """spec -> item index -> (stage, message)."""
    flags: dict[FeatureSpec, dict[int, list[str]]] = field(default_factory=dict)
    """spec -> item index -> the plausibility warnings its value carries (clean scans absent)."""

    @property
    def items(self) -> list[ScanItem]:
        """The dataset's scans, in table order."""
        return self.dataset.items

    def inputs(self, spec: FeatureSpec, cfg: PipelineConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Regression inputs of the scans that have them.

        Args:
            spec: Which cached quantity.
            cfg: The config whose ``features.p`` a derived method (``cpd``) resamples to; default
                ``spec.cfg``.

        Returns:
            ``(X, index)``: (n_valid, d) float64 inputs and the (n_valid,) item indices.
        """
        m = get_method(spec.method)
        cfg = cfg or spec.cfg
        idx, rows = [], []
        for i, v in enumerate(self.vectors[spec]):
            if v is not None:
                idx.append(i)
                rows.append(m.inputs(v, cfg))
        if not rows:
            return np.zeros((0, 0)), np.zeros(0, np.int64)
        return np.stack(rows), np.asarray(idx, np.int64)

    def failure_summary(self, spec: FeatureSpec, n_examples: int = 5) -> FailureSummary:
        """Count, per-stage counts and the first messages of a spec's excluded scans."""
        f = self.failures.get(spec, {})
        s = FailureSummary(count=len(f), by_stage=dict(Counter(st for st, _ in f.values())))
        s.examples = [f"{self.items[i].scan_id}: {st}: {msg}" for i, (st, msg) in sorted(f.items())[:n_examples]]
        return s


# -- driver ---------------------------------------------------------------------------------------


def _lookup_index(dataset: Dataset, cache: Any) -> tuple[list[str | None], list[dict[str, float]]]:
    keys = [dataset.index_key(it) for it in dataset.items]
    got = cache.get_many([k for k in keys if k], INDEX_CONFIG)
    shas: list[str | None] = []
    truths: list[dict[str, float]] = []
    for it, k in zip(dataset.items, keys, strict=True):
        e = got.get(k) if k else None
        shas.append(None if e is None else e.diagnostics.get("sha256"))
        truths.append({**dict(it.truth), **({} if e is None else dict(e.diagnostics.get("truth") or {}))})
    return shas, truths


def extract_features(
    dataset: Dataset,
    specs: Sequence[FeatureSpec],
    cache: Any,
    *,
    template: Any = None,
    workers: int = 2,
    progress: bool = True,
) -> tuple[FeatureTable, ExtractionReport]:
    """Cache every spec's vector for every scan of ``dataset``; return them.

    Args:
        dataset: What to extract (``datasets.open_dataset``).
        specs: (method, pipeline config) pairs; methods must be registered.
        cache: A ``FeatureCache``.
        template: The template (default: the shipped WJ-8); workers load it from its path.
        workers: Processes (1 = in this process). Results do not depend on it.
        progress: A tqdm bar on stderr (scans to compute).

    Returns:
        ``(table, report)``.

    Raises:
        MethodError: A spec names an unknown method.
    """
    from cpd_viewer.template import load_template

    t_start = time.perf_counter()
    template = template or load_template()
    template_dir = str(template.path) if template.path is not None else None
    specs = list(dict.fromkeys(specs))
    methods: dict[str, Method] = {s.method: get_method(s.method) for s in specs}
    code, tfp = code_fingerprint(), template_fingerprint(template)
    keys = {s: spec_key(s, code, tfp) for s in specs}
    items = dataset.items
    rep = ExtractionReport(n_scans=len(items), n_entries=len(items) * len(specs))
    by_f = dataset.by_fastener()
    index_of = {id(it): i for i, it in enumerate(items)}

    def entry_shas(shas: list[str | None]) -> dict[FeatureSpec, list[str | None]]:
        out: dict[FeatureSpec, list[str | None]] = {}
        for s in specs:
            m = methods[s.method]
            col: list[str | None] = []
            for i, it in enumerate(items):
                sha = shas[i]
                if sha is None:
                    col.append(None)
                elif m.needs_reference:
                    ref = refs[it.fastener]
                    rsha = None if ref is None else shas[index_of[id(ref)]]
                    col.append(None if rsha is None else pair_sha(sha, rsha))
                else:
                    col.append(sha)
            out[s] = col
        return out

    refs = {f: dataset.reference(f) for f in by_f}
    shas, _ = _lookup_index(dataset, cache)
    eshas = entry_shas(shas)
    present: dict[FeatureSpec, set[str]] = {}
    for s in specs:
        known = [e for e in eshas[s] if e is not None]
        missing = set(cache.missing(known, keys[s])) if known else set()
        present[s] = set(known) - missing
    tasks: list[FastenerTask] = []
    spec_payload = [(s.method, config_to_dict(s.cfg), keys[s]) for s in specs]
    for f, its in by_f.items():
        todo = []
        for it in its:
            i = index_of[id(it)]
            need = False
            for s in specs:
                m = methods[s.method]
                if m.needs_reference and refs[f] is None:
                    continue
                e = eshas[s][i]
                if e is None or e not in present[s]:
                    need = True
                    break
            if need:
                todo.append(i)
        rep.cached += sum(1 for s in specs for it in its if eshas[s][index_of[id(it)]] in present[s])
        if todo:
            ref = refs[f]
            tasks.append(FastenerTask(f, todo, None if ref is None else index_of[id(ref)], spec_payload))

    n_todo = sum(len(t.todo) for t in tasks)
    outcomes: list[FastenerOutcome] = []
    if tasks:
        from tqdm import tqdm

        bar = tqdm(
            total=n_todo, desc="features", unit="scan", file=sys.stderr, disable=not progress, dynamic_ncols=True
        )
        try:
            stats = run_jobs(
                run_fastener, tasks, workers=workers, init=init_worker,
                initargs=(dataset, template_dir, str(cache.root), plugin_modules()),
                on_result=lambda task, o: outcomes.append(o),
                on_error=lambda task, err: rep.errors.append(f"worker: {type(err).__name__}: {err}"),
                on_progress=bar.update,
            )  # fmt: skip
            rep.workers = stats.workers
        finally:
            bar.close()
    timings: dict[str, list[float]] = {}
    for o in outcomes:
        rep.scans_loaded += o.loaded
        rep.cached += o.cached
        rep.computed += o.computed
        rep.failed_now += o.failed
        rep.errors.extend(o.errors)
        for k, v in o.timings.items():
            timings.setdefault(k, []).extend(v)
    rep.timings_s = {k: float(np.median(v)) for k, v in timings.items()}

    # Read everything back from the cache.
    shas, truths = _lookup_index(dataset, cache)
    eshas = entry_shas(shas)
    vectors: dict[FeatureSpec, list[np.ndarray | None]] = {}
    failures: dict[FeatureSpec, dict[int, tuple[str, str]]] = {}
    flags: dict[FeatureSpec, dict[int, list[str]]] = {}
    for s in specs:
        m = methods[s.method]
        got = cache.get_many([e for e in eshas[s] if e is not None], keys[s])
        col: list[np.ndarray | None] = []
        fails: dict[int, tuple[str, str]] = {}
        flagged: dict[int, list[str]] = {}
        for i, it in enumerate(items):
            e = eshas[s][i]
            entry = got.get(e) if e is not None else None
            if entry is not None and entry.ok:
                col.append(np.asarray(entry.features, np.float64))
                if entry.diagnostics.get("flags"):
                    flagged[i] = list(entry.diagnostics["flags"])
                continue
            col.append(None)
            if entry is not None:
                fails[i] = (str(entry.failed_stage), str(entry.message))
            elif m.needs_reference and refs[it.fastener] is None:
                fails[i] = ("reference", f"fastener {it.fastener} has no 0-degree scan to use as reference")
            elif m.needs_reference and shas[i] is not None:
                fails[i] = ("reference", "the reference scan could not be loaded")
            else:
                fails[i] = ("error", "not computed (see the run's errors)")
        vectors[s] = col
        failures[s] = fails
        flags[s] = flagged
    table = FeatureTable(dataset, specs, shas, truths, vectors, failures, flags)
    for s in specs:
        rep.failures[s.label] = table.failure_summary(s)
    rep.seconds = time.perf_counter() - t_start
    return table, rep


__all__ = [
    "ExtractionError",
    "ExtractionReport",
    "FailureSummary",
    "FeatureSpec",
    "FeatureTable",
    "INDEX_CONFIG",
    "code_fingerprint",
    "extract_features",
    "pair_sha",
    "spec_key",
    "template_fingerprint",
]
