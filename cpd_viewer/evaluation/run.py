"""One-call API behind ``cpd-viewer evaluate`` and ``cpd-viewer sweep``.

    from cpd_viewer.evaluation import SynthDataset, evaluate_dataset, Protocol, TrainingSettings
    from cpd_viewer.store.features import FeatureCache

    ds = SynthDataset(50, 5, seed=0, scale=1.0)
    result = evaluate_dataset(ds, ["cpd", "icp", "gap", "centerline-icp"], cache=FeatureCache("cache"))
    result["methods"]["cpd"]["summary"]["rmse_states"]   # {"mean", "std", "min", "max"}

The result dicts follow the schemas documented in ``evaluate.py`` (evaluation) and
:func:`sweep_dataset` (sweep); ``write_json`` writes them atomically with NaN as null.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from cpd_viewer import __version__, atomic
from cpd_viewer.config import PipelineConfig, config_hash, config_to_dict
from cpd_viewer.evaluation.datasets import Dataset
from cpd_viewer.evaluation.evaluate import (
    FORMAT,
    PAPER_TABLE3_STATES,
    PAPER_TABLE4_STATES,
    MethodEntry,
    Protocol,
    evaluate_method,
    evaluate_table,
)
from cpd_viewer.evaluation.extract import FeatureSpec, extract_features
from cpd_viewer.evaluation.methods import get_method
from cpd_viewer.evaluation.report import git_info, machine_info
from cpd_viewer.jsonable import jsonable
from cpd_viewer.model.settings import TrainingSettings

SWEEP_FORMAT = "cpd_viewer.sweep/1"


def write_json(path: str | os.PathLike[str], data: dict[str, Any]) -> Path:
    """Write ``data`` as JSON (NaN/inf as null) atomically (``cpd_viewer.atomic``)."""
    return atomic.write_json(path, data)


def provenance(dataset: Dataset, cfg: PipelineConfig, command: str) -> dict[str, Any]:
    """Command, time, commit, machine, dataset and config: the head of every result."""
    g = git_info()
    return {
        "command": command,
        "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "commit": g["commit"],
        "dirty": g["dirty"],
        "cpd_viewer_version": __version__,
        "machine": machine_info(),
        "dataset": dataset.describe(),
        "pipeline": config_to_dict(cfg),
        "config_hash": config_hash(cfg),
    }


def with_k(cfg: PipelineConfig, k: int) -> PipelineConfig:
    """``cfg`` with ``normals.k = k``."""
    return replace(cfg, normals=replace(cfg.normals, k=int(k)))


def with_p(cfg: PipelineConfig, p: int) -> PipelineConfig:
    """``cfg`` with ``features.p = p``."""
    return replace(cfg, features=replace(cfg.features, p=int(p)))


def evaluate_dataset(
    dataset: Dataset,
    methods: Sequence[str],
    *,
    cache: Any,
    cfg: PipelineConfig | None = None,
    protocol: Protocol | None = None,
    settings: TrainingSettings | None = None,
    template: Any = None,
    workers: int = 2,
    progress: bool = True,
    command: str = "",
    prefetch_k: Sequence[int] = (),
    on_fit: Callable[[str, int, int], None] | None = None,
) -> dict[str, Any]:
    """Extract (through the cache) and evaluate ``methods`` on ``dataset``.

    Args:
        dataset: ``open_dataset(...)``.
        methods: Registered method names.
        cache: A ``FeatureCache``.
        cfg: Pipeline config (default ``PipelineConfig()``); ``features.p`` and ``normals.k``
            are the CPD method's p and k.
        protocol: Splits (default: the paper's 45/5 holdout x 10, seed 0).
        settings: Training settings shared by every method (default
            ``TrainingSettings.evaluation()``: the paper's single 10-unit net).
        workers: Extraction processes.
        prefetch_k: Extra k values whose CPD profiles are cached in the same extraction pass
            (so a later ``sweep`` over them computes nothing).
        on_fit: Called with (method, repetition, n_repetitions) after each fit.

    Returns:
        The evaluation result dict (schema: ``cpd_viewer.evaluation.evaluate``).
    """
    cfg = cfg or PipelineConfig()
    protocol = protocol or Protocol()
    settings = settings or TrainingSettings.evaluation()
    for m in methods:
        get_method(m)
    specs = [FeatureSpec(m, cfg) for m in methods]
    extra = [FeatureSpec("cpd", with_k(cfg, k)) for k in prefetch_k if int(k) != cfg.normals.k]
    head = provenance(dataset, cfg, command)
    table, rep = extract_features(dataset, specs + extra, cache, template=template, workers=workers, progress=progress)
    t0 = time.perf_counter()
    body = evaluate_table(table, [MethodEntry(s.method, s, cfg) for s in specs], protocol, settings, on_fit=on_fit)
    ex = rep.to_dict()
    ex["regression_seconds"] = round(time.perf_counter() - t0, 3)
    ex["failures"] = {k: v for k, v in ex["failures"].items() if k in set(methods)}
    return {
        "format": FORMAT,
        **head,
        **body,
        "extraction": ex,
        "paper": {
            "table4_rmse_states": PAPER_TABLE4_STATES,
            "table3_rmse_states": {f"{p},{k}": v for (p, k), v in PAPER_TABLE3_STATES.items()},
        },
    }


def sweep_dataset(
    dataset: Dataset,
    *,
    cache: Any,
    ps: Sequence[int] = (2000, 4000, 7000),
    ks: Sequence[int] = (6, 16, 32),
    cfg: PipelineConfig | None = None,
    protocol: Protocol | None = None,
    settings: TrainingSettings | None = None,
    template: Any = None,
    workers: int = 2,
    progress: bool = True,
    command: str = "",
    on_fit: Callable[[str, int, int], None] | None = None,
) -> dict[str, Any]:
    """CPD RMSE per (p, k) cell on the same splits (the paper's Table 3).

    One pipeline run per scan and k (the k runs share preprocess .. crop and the plane); each
    p is resampled from the cached sorted profile.

    Returns:
        ``{"format": "cpd_viewer.sweep/1", <provenance>, "grid": {"p": [...], "k": [...]},
        "protocol": {...}, "regression": {...}, "extraction": {...},
        "cells": {"p,k": {"rmse_states" | "rmse_deg" | "rmse_mm": {"mean", "std", "min", "max"},
        "per_repetition_states": [...], "pooled": Metrics, "n_scans_valid": int, "fit_seconds": float}},
        "failures": {k: {"count", "by_stage", "examples"}}, "paper_table3_rmse_states": {"p,k": x}}``.
    """
    cfg = cfg or PipelineConfig()
    protocol = protocol or Protocol()
    settings = settings or TrainingSettings.evaluation()
    ps = [int(p) for p in ps]
    ks = [int(k) for k in ks]
    for p in ps:
        with_p(cfg, p)  # validates
    specs = {k: FeatureSpec("cpd", with_k(cfg, k)) for k in ks}
    head = provenance(dataset, cfg, command)
    table, rep = extract_features(
        dataset, list(specs.values()), cache, template=template, workers=workers, progress=progress
    )
    splits = protocol.splits([it.fastener for it in table.items])
    cells: dict[str, Any] = {}
    t0 = time.perf_counter()
    for k in ks:
        for p in ps:
            entry = MethodEntry(f"cpd p={p} k={k}", specs[k], with_p(with_k(cfg, k), p))
            r = evaluate_method(table, entry, splits, settings, seed=protocol.seed, on_fit=on_fit)
            cells[f"{p},{k}"] = {
                "rmse_states": r["summary"]["rmse_states"],
                "rmse_deg": r["summary"]["rmse_deg"],
                "rmse_mm": r["summary"]["rmse_mm"],
                "per_repetition_states": [x["metrics"]["rmse_states"] for x in r["repetitions"]],
                "pooled": r["pooled"],
                "n_scans_valid": r["n_scans_valid"],
                "fit_seconds": round(sum(x.get("fit_seconds", 0.0) for x in r["repetitions"]), 3),
            }
    ex = rep.to_dict()
    ex["regression_seconds"] = round(time.perf_counter() - t0, 3)
    return jsonable(
        {
            "format": SWEEP_FORMAT,
            **head,
            "grid": {"p": ps, "k": ks},
            "protocol": {**asdict(protocol), "repetitions": len(splits)},
            "regression": settings.regression_json(),
            "extraction": ex,
            "cells": cells,
            "failures": {str(k): table.failure_summary(s).to_dict() for k, s in specs.items()},
            "paper_table3_rmse_states": {f"{p},{k}": v for (p, k), v in PAPER_TABLE3_STATES.items()},
        }
    )


__all__ = ["evaluate_dataset", "provenance", "sweep_dataset", "with_k", "with_p", "write_json"]
