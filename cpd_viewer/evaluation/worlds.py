"""Evaluation across synthetic worlds: every method on several presets, next to its floor, and
trained on one world / tested on another.

``evaluate_worlds(["default", "wide", "hex-flange/wide"], methods, ...)`` builds, per world, a
virtual synthetic dataset (``SynthDataset(world=...)``) and the template a user of that fastener
family and vehicle would have (``world_template``), extracts every method and its floor
(``floors.FLOOR_OF``) through the feature cache, evaluates them on the same fastener-grouped
splits, and (``cross=[("default", "wide"), ...]``) fits each method on all fasteners of one world
and scores it on all fasteners of another.

JSON schema (``format: "cpd_viewer.robustness/1"``)::

    {"format", "command", "created_at", "commit", "dirty", "cpd_viewer_version", "machine",
     "pipeline", "config_hash", "protocol", "regression",
     "worlds": {name: {"world": describe(world), "dataset": Dataset.describe(), "template": str,
                       "extraction": ExtractionReport.to_dict(),
                       "methods": {method: <evaluate.evaluate_method() object without predictions>
                                   + {"floor": floor method name or null, "floor_rmse_states": mean or null,
                                      "above_floor_states": mean - floor or null}},
                       "learning": {method: learning.learning_curve() + {"fasteners_for": {target:
                                    learning.fasteners_for()}}}}},
     "cross": [{"train": world, "test": world, "methods": {method: {"metrics": Metrics,
               "vs_true_angle": Metrics or null, "n_train", "n_test", "big_errors": {...}}}}]}
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

from cpd_viewer.config import PipelineConfig
from cpd_viewer.evaluation.ambiguity import neighbour_check
from cpd_viewer.evaluation.datasets import SynthDataset
from cpd_viewer.evaluation.error_bound import model_error_bound_deg
from cpd_viewer.evaluation.evaluate import (
    BIG_ERROR_STATES,
    LOW_CONFIDENCE_STATES,
    MethodEntry,
    Protocol,
    evaluate_table,
    model_uncertainty_deg,
)
from cpd_viewer.evaluation.extract import FeatureSpec, FeatureTable, extract_features
from cpd_viewer.evaluation.floors import FLOOR_OF
from cpd_viewer.evaluation.learning import fasteners_for, learning_curve
from cpd_viewer.evaluation.methods import get_method
from cpd_viewer.evaluation.metrics import compute_metrics
from cpd_viewer.model.settings import TrainingSettings

FORMAT = "cpd_viewer.robustness/1"


def world_template(world: Any, cache_root: str | Path, *, scale: float = 1.0) -> Any:
    """The template a user of ``world``'s fastener family and vehicle has, saved under
    ``cache_root/templates/`` (the extraction workers load it from there) and loaded back.

    The WJ-8 family (``wj8``) uses the shipped template (``assets/templates/wj8``) with the
    nominal pose of the world's camera standoff; other families the synthetic family template
    (``synth.template_spec.synth_template``: regions derived from the family's geometry and
    tolerances). Cached by the family's geometry, tolerances, camera and the synth code.
    """
    from cpd_viewer.provenance import source_fingerprint
    from cpd_viewer.synth.scanner import nominal_T_scan_template
    from cpd_viewer.template import load_template, save_template

    if world.family == "wj8":
        shipped = load_template()
        if abs(shipped.nominal_T_scan_template[2, 3] - world.scanner.standoff_mm) < 1e-9:
            return shipped
        key_src = {"shipped": "wj8", "standoff_mm": world.scanner.standoff_mm}
    else:
        key_src = {
            "fastener": asdict(world.fastener),
            "standoff_mm": world.scanner.standoff_mm,
            "projector_baseline_mm": world.scanner.projector_baseline_mm,
            "scale": scale,
            "synth": source_fingerprint("cpd_viewer.synth", "cpd_viewer.core"),
        }
    key = hashlib.sha256(json.dumps(key_src, sort_keys=True, default=list).encode()).hexdigest()[:16]
    out = Path(cache_root) / "templates" / f"{world.family}-{key}"
    if (out / "template.json").is_file():
        return load_template(out)
    if world.family == "wj8":
        tpl = replace(
            load_template(),
            nominal_T_scan_template=nominal_T_scan_template(world.scanner.standoff_mm),
            name=f"WJ-8 ({world.scanner.standoff_mm:g} mm standoff)",
        )
    else:
        from cpd_viewer.synth.template_spec import scanner_for_template, synth_template

        tpl = synth_template(world.fastener, name=world.family, scale=scale, **scanner_for_template(world.scanner))
    save_template(tpl, out)
    return load_template(out)


def _strip(method_result: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in method_result.items() if k != "predictions"}


def cross_evaluate(
    train: FeatureTable,
    test: FeatureTable,
    spec_train: FeatureSpec,
    spec_test: FeatureSpec,
    cfg: PipelineConfig,
    settings: TrainingSettings,
    seed: int = 0,
) -> dict[str, Any]:
    """Fit ``spec``'s method on every valid scan of ``train``; score it on every valid scan of ``test``."""
    m = get_method(spec_train.method)
    Xa, ia = train.inputs(spec_train, cfg)
    Xb, ib = test.inputs(spec_test, cfg)
    if len(ia) < 2 or len(ib) == 0 or Xa.shape[1] != Xb.shape[1]:
        return {"skipped": f"{len(ia)} training / {len(ib)} test scans, {Xa.shape[1:]} vs {Xb.shape[1:]} features"}
    ya = np.array([train.items[i].angle_deg for i in ia])
    ga = np.array([train.items[i].fastener for i in ia])
    yb = np.array([test.items[i].angle_deg for i in ib])
    tb = np.array([float(test.truth[i].get("true_angle_deg", np.nan)) for i in ib])
    model = m.make_regressor(settings, seed, train.dataset.pitch_mm)
    model.fit(Xa, ya, groups=ga)
    pred = np.asarray(model.predict(Xb), np.float64).reshape(-1)
    pitch = test.dataset.pitch_mm
    flagged = test.flags.get(spec_test, {})
    sigma = model_uncertainty_deg(model)
    low_conf = sigma is not None and sigma > LOW_CONFIDENCE_STATES * 45.0
    bound = model_error_bound_deg(model)
    unbounded = bound is not None and bound > BIG_ERROR_STATES * 45.0
    chk = neighbour_check(Xa, ya, Xb)
    amb, novel = chk.ambiguous, chk.novel
    big = np.abs(pred - yb) > BIG_ERROR_STATES * 45.0
    model_flag = low_conf or unbounded
    unflagged = int(
        sum(
            1
            for j, i in enumerate(ib)
            if big[j] and i not in flagged and not amb[j] and not novel[j] and not model_flag
        )
    )
    return {
        "n_train": int(len(ia)),
        "n_test": int(len(ib)),
        "metrics": compute_metrics(yb, pred, pitch_mm=pitch).to_dict(),
        "vs_true_angle": compute_metrics(tb, pred, pitch_mm=pitch).to_dict() if np.isfinite(tb).all() else None,
        "big_errors": {
            "threshold_states": BIG_ERROR_STATES,
            "n": int(big.sum()),
            "unflagged": unflagged,
            "low_confidence": bool(low_conf),
            "error_bound_deg": bound,
            "unbounded": bool(unbounded),
            "n_ambiguous_predictions": int(amb.sum()),
            "n_novel_predictions": int(novel.sum()),
        },
    }


def with_floors(methods: Sequence[str]) -> list[str]:
    """``methods`` followed by the floor of each that has one (no duplicates)."""
    out = list(dict.fromkeys(methods))
    for m in methods:
        f = FLOOR_OF.get(m)
        if f is not None and f not in out:
            out.append(f)
    return out


def evaluate_worlds(
    worlds: Sequence[str],
    methods: Sequence[str],
    *,
    n_fasteners: int,
    repeats: int,
    cache: Any,
    seed: int = 0,
    scale: float = 0.5,
    cfg: PipelineConfig | None = None,
    protocol: Protocol | None = None,
    settings: TrainingSettings | None = None,
    cross: Sequence[tuple[str, str]] = (),
    learning: Sequence[str] = (),
    learning_sizes: Sequence[int] = (1, 2, 3, 5, 10, 20, 45),
    learning_repetitions: int = 5,
    learning_targets: Sequence[float] = (0.2, 0.1),
    workers: int = 2,
    progress: bool = True,
    command: str = "",
    log: Callable[[str], None] = lambda m: None,
) -> dict[str, Any]:
    """The robustness evaluation (module docstring); floors are added to ``methods``.

    ``learning``: methods whose learning curves (``learning.learning_curve``) are computed on
    every world's table (held-out error vs labelled fasteners, and the 2-sigma coverage), with
    how many fasteners each ``learning_targets`` error needs."""
    from cpd_viewer.evaluation.run import provenance
    from cpd_viewer.synth.worlds import describe, world

    cfg = cfg or PipelineConfig()
    protocol = protocol or Protocol()
    settings = settings or TrainingSettings.evaluation()
    all_methods = with_floors([*methods, *(m for m in learning if m not in methods)])
    for m in all_methods:
        get_method(m)
    specs = [FeatureSpec(m, cfg) for m in all_methods]
    names = list(dict.fromkeys([*worlds, *(w for pair in cross for w in pair)]))
    tables: dict[str, FeatureTable] = {}
    out: dict[str, Any] = {"format": FORMAT, "worlds": {}, "cross": []}
    head: dict[str, Any] | None = None
    for name in names:
        w = world(name, scale=scale)
        ds = SynthDataset(n_fasteners, repeats, seed=seed, scale=scale, world=name)
        tpl = world_template(w, cache.root)
        if head is None:
            head = provenance(ds, cfg, command)
            head.pop("dataset", None)
        log(f"world {name}: {len(ds.items)} scans, template {tpl.name}")
        t0 = time.perf_counter()
        table, rep = extract_features(ds, specs, cache, template=tpl, workers=workers, progress=progress)
        tables[name] = table
        if name not in worlds:
            continue
        body = evaluate_table(table, [MethodEntry(s.method, s, cfg) for s in specs], protocol, settings)
        res: dict[str, Any] = {}
        for m in methods:
            r = _strip(body["methods"][m])
            f = FLOOR_OF.get(m)
            fr = body["methods"].get(f) if f else None
            fmean = fr["summary"]["rmse_states"]["mean"] if fr else None
            mean = r["summary"]["rmse_states"]["mean"]
            r.update(
                floor=f,
                floor_rmse_states=fmean,
                above_floor_states=(mean - fmean) if mean is not None and fmean is not None else None,
            )
            res[m] = r
        for f in all_methods:
            if f not in res:
                res[f] = _strip(body["methods"][f])
        curves: dict[str, Any] = {}
        for lm in learning:
            spec = next(sp for sp in specs if sp.method == lm)
            c = learning_curve(
                table,
                spec,
                cfg,
                settings,
                sizes=learning_sizes,
                n_test=protocol.n_test_fasteners,
                repetitions=learning_repetitions,
                seed=protocol.seed,
            )
            c["fasteners_for"] = {str(t): fasteners_for(c, t) for t in learning_targets}
            curves[lm] = c
            log(f"world {name}: learning curve of {lm} done")
        out["worlds"][name] = {
            "world": describe(w),
            "dataset": ds.describe(),
            "template": tpl.name,
            "extraction": {**rep.to_dict(), "seconds": round(time.perf_counter() - t0, 1)},
            "methods": res,
            "learning": curves,
        }
        if "protocol" not in out:
            out["protocol"], out["regression"] = body["protocol"], body["regression"]
    for a, b in cross:
        row: dict[str, Any] = {"train": a, "test": b, "methods": {}}
        for s in specs:
            if s.method in methods:
                row["methods"][s.method] = cross_evaluate(tables[a], tables[b], s, s, cfg, settings, protocol.seed)
        out["cross"].append(row)
    assert head is not None
    return {**head, **out}


__all__ = ["FORMAT", "cross_evaluate", "evaluate_worlds", "with_floors", "world_template"]
