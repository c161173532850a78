"""The evaluation protocol: every method, the same fastener-grouped splits, the same metrics.

``evaluate_table(table, entries, protocol, settings)`` fits each method's regressor on the
training fasteners of every repetition and scores it on the test fasteners. The splits are
drawn once over *all* scans of the dataset (``splits.iter_splits``) and shared by every method;
a method's failed scans are then dropped from its train and test parts (and counted), so no
method gets easier test fasteners than another.

Labels are the nominal angles (0 ... 270 degrees) as in the paper; errors are reported in
states (degrees / 45, the paper's RMSE), degrees and bolt travel mm (pitch * degrees / 360).
Where the truth is known (synthetic data) the RMSE against the *true* bolt angle is reported too.

JSON schema (``format: "cpd_viewer.evaluation/1"``; what ``cpd-viewer evaluate --json`` writes)::

    {
      "format": "cpd_viewer.evaluation/1",
      "command": str, "created_at": ISO 8601 UTC, "commit": str, "dirty": bool,
      "cpd_viewer_version": str, "machine": {"cpu", "cores", "ram_gib", "python", "platform", ...},
      "dataset": Dataset.describe() (kind, n_scans, n_fasteners, pitch_mm, synth/seed/scale or manifest),
      "pipeline": PipelineConfig as a dict, "config_hash": str,
      "protocol": {"split": "holdout"|"lofo"|"kfold", "n_test_fasteners", "repetitions", "seed",
                   "k_folds", "splits": [{"rep": int, "test_fasteners": [str]}]},
      "regression": TrainingSettings.regression_json() (trainer, hidden, members, scalar_candidates,
                    inner_folds, max_iter),
      "extraction": ExtractionReport.to_dict() (counts, timings, failures per method),
      "methods": {name: {
          "description": str, "spec": {"method", "k", "p"}, "n_features": int,
          "n_scans_valid": int, "n_scans_failed": int,
          "big_errors": {"threshold_states": 2, "n": predictions more than 2 states off, "unflagged":
                         those with no flag of any kind (the scan's plausibility flags, a
                         low-confidence model, an ambiguous feature value, a novel scan, an unbounded
                         model: ``error_bound``), "n_flagged_predictions", "n_low_confidence_predictions",
                         "n_ambiguous_predictions", "n_novel_predictions", "n_unbounded_predictions",
                         "unflagged_examples": [str]},
          "failures": {"count", "by_stage": {stage: n}, "examples": [str]},
          "summary": {metric: {"mean", "std", "min", "max"}} for rmse_states, rmse_deg, rmse_mm,
                     mae_deg, within_half_state; "best_repetition": int, "worst_repetition": int,
          "pooled": Metrics (all test predictions of all repetitions together),
          "pooled_vs_true_angle": Metrics or null,
          "per_state": [{"state": 1..7, "angle_deg", "n", "rmse_states_pooled", "rmse_deg_pooled",
                         "rmse_states_mean", "rmse_states_std", "bias_deg_pooled"}],
          "per_direction": {"tighten"|"loosen": {"n", "rmse_states_pooled", "rmse_deg_pooled",
                            "rmse_states_mean", "rmse_states_std", "bias_deg_pooled"}},
          "repetitions": [{"rep", "test_fasteners", "n_train", "n_test", "fit_seconds", "uncertainty_deg",
                           "coverage_2sigma", "coverage_2sigma_vs_true", "low_confidence",
                           "error_bound_deg", "unbounded",
                           "metrics": Metrics, "per_state": {angle: {"n", "rmse_states"}},
                           "per_direction": {dir: {"n", "rmse_states"}}, "regressor": {...}}],
          "calibration": {"coverage_2sigma_mean": share of held-out predictions within twice the
                          model's stated uncertainty (mean over repetitions) or null,
                          "uncertainty_deg_mean"},
          "predictions": {"columns": ["rep", "scan_id", "fastener", "angle_deg", "direction",
                                      "repeat", "pred_deg", "true_angle_deg", "low_confidence",
                                      "ambiguous", "neighbour_spread_deg", "novel", "unbounded"],
                          "rows": [[...]]}
      }},
      "paper": {"table4_rmse_states": {...}, "table3_rmse_states": {...}}
    }

``Metrics`` is ``metrics.Metrics.to_dict()``: n, rmse_states, rmse_deg, rmse_mm, mae_deg,
max_abs_deg, bias_deg, within_half_state. NaN is written as null.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from cpd_viewer.config import PipelineConfig
from cpd_viewer.evaluation.ambiguity import neighbour_check
from cpd_viewer.evaluation.error_bound import BIG_ERROR_STATES, model_error_bound_deg
from cpd_viewer.evaluation.extract import FeatureSpec, FeatureTable
from cpd_viewer.evaluation.methods import get_method
from cpd_viewer.evaluation.metrics import ANGLES_DEG, compute_metrics
from cpd_viewer.evaluation.splits import iter_splits
from cpd_viewer.model.settings import TrainingSettings

FORMAT = "cpd_viewer.evaluation/1"


LOW_CONFIDENCE_STATES = 0.5
"""A fitted model whose stated uncertainty (``uncertainty_deg_``: its inner fastener-grouped CV
RMSE, or the net's validation RMSE on held-out fasteners) exceeds this many states cannot tell
neighbouring states apart on a fastener it has not seen: each of its predictions is flagged
'low confidence' (the app does the same with the model's cross-validated RMSE)."""


def model_uncertainty_deg(model: Any) -> float | None:
    """What a fitted regressor says about its error on unseen fasteners (degrees), or None."""
    sigma = getattr(model, "uncertainty_deg_", None)
    if sigma is None:
        m = getattr(model, "metrics_", None)
        if isinstance(m, dict) and m.get("n_val_groups") and m.get("val_rmse_deg") is not None:
            # the net's early-stopping validation held out whole fasteners (5+ fasteners)
            sigma = m["val_rmse_deg"] if m.get("grouped_validation") else None
    return None if sigma is None or not math.isfinite(float(sigma)) else float(sigma)


PAPER_TABLE4_STATES = {"cpd": 0.2196, "icp": 1.4355, "gap": 0.8673, "centerline-icp": 0.9271}
"""Table 4 of the paper (printed with 'mm' there, but CPD's 0.2196 matches Table 3's state RMSE
at p = 4000, k = 16 (0.2201), so we read them as state units)."""

PAPER_TABLE3_STATES = {
    (2000, 6): 0.9031,
    (2000, 16): 0.3054,
    (2000, 32): 0.3579,
    (4000, 6): 0.8653,
    (4000, 16): 0.2201,
    (4000, 32): 0.2657,
    (7000, 6): 0.8835,
    (7000, 16): 0.3081,
    (7000, 32): 0.3543,
}
"""Table 3 of the paper: CPD RMSE (states) per (p, k)."""


@dataclass(frozen=True)
class Protocol:
    """Which splits: the paper's 45/5 holdout x 10, leave-one-fastener-out or grouped k-fold."""

    split: str = "holdout"
    """'holdout' | 'lofo' | 'kfold'."""
    n_test_fasteners: int = 5
    """Holdout: test fasteners per repetition (the paper: 5 of 50)."""
    repetitions: int = 10
    """Holdout: repetitions, each a different random choice of test fasteners."""
    k_folds: int = 5
    """kfold: folds of whole fasteners."""
    seed: int = 0
    """Seeds the splits and the regressors (repetition r uses seed + r)."""

    def __post_init__(self) -> None:
        if self.split not in ("holdout", "lofo", "kfold"):
            raise ValueError(f"split must be holdout, lofo or kfold, got {self.split!r}")
        if self.n_test_fasteners < 1 or self.repetitions < 1 or self.k_folds < 2:
            raise ValueError("need n_test_fasteners >= 1, repetitions >= 1 and k_folds >= 2")

    def splits(self, groups: Sequence[str]) -> list[tuple[np.ndarray, np.ndarray]]:
        """(train, test) item-index pairs over all scans."""
        if self.split == "holdout":
            kw: dict[str, Any] = {
                "n_test_groups": self.n_test_fasteners,
                "repetitions": self.repetitions,
                "seed": self.seed,
            }
        elif self.split == "kfold":
            kw = {"n_splits": self.k_folds, "seed": self.seed}
        else:
            kw = {}
        return list(iter_splits(self.split, np.asarray(groups), **kw))


@dataclass(frozen=True)
class MethodEntry:
    """One row of the comparison: a name, the cached spec and the config its inputs derive with."""

    name: str
    spec: FeatureSpec
    cfg: PipelineConfig


def _nan_to_none(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _nan_to_none(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_nan_to_none(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return None if not math.isfinite(float(x)) else float(x)
    if isinstance(x, np.integer):
        return int(x)
    return x


def _rmse(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e**2))) if len(e) else float("nan")


def _stats(v: Sequence[float]) -> dict[str, float]:
    a = np.asarray([x for x in v if x is not None and math.isfinite(x)], dtype=np.float64)
    if len(a) == 0:
        return {"mean": float("nan"), "std": float("nan"), "min": float("nan"), "max": float("nan")}
    return {
        "mean": float(a.mean()),
        "std": float(a.std(ddof=1)) if len(a) > 1 else 0.0,
        "min": float(a.min()),
        "max": float(a.max()),
    }


def _regressor_info(model: Any) -> dict[str, Any]:
    if hasattr(model, "info"):
        return dict(model.info())
    m = getattr(model, "metrics_", None)
    if isinstance(m, dict):
        keep = ("n_iter", "best_iter", "stop_reason", "val_rmse_deg", "train_rmse_deg", "n_train", "n_val")
        return {"model": type(model).__name__, **{k: m.get(k) for k in keep if k in m}}
    return {"model": type(model).__name__}


def evaluate_method(
    table: FeatureTable,
    entry: MethodEntry,
    splits: list[tuple[np.ndarray, np.ndarray]],
    settings: TrainingSettings,
    *,
    seed: int = 0,
    on_fit: Callable[[str, int, int], None] | None = None,
) -> dict[str, Any]:
    """Fit and score one method on every split. Returns its ``methods[name]`` JSON object."""
    m = get_method(entry.spec.method)
    items = table.items
    pitch = table.dataset.pitch_mm
    X, idx = table.inputs(entry.spec, entry.cfg)
    valid = np.zeros(len(items), bool)
    valid[idx] = True
    pos = np.full(len(items), -1, np.int64)
    pos[idx] = np.arange(len(idx))
    angle = np.array([it.angle_deg for it in items], np.float64)
    fast = np.array([it.fastener for it in items])
    direction = np.array([it.direction for it in items])
    true_angle = np.array([float(table.truth[i].get("true_angle_deg", np.nan)) for i in range(len(items))])
    fails = table.failure_summary(entry.spec)
    reps, rows = [], []
    for r, (tr_all, te_all) in enumerate(splits):
        tr = tr_all[valid[tr_all]]
        te = te_all[valid[te_all]]
        rec: dict[str, Any] = {
            "rep": r,
            "test_fasteners": sorted(set(fast[te_all].tolist())),
            "n_train": int(len(tr)),
            "n_test": int(len(te)),
        }
        if len(tr) < 2 or len(te) == 0:
            rec.update(
                metrics=compute_metrics([], []).to_dict(),
                per_state={},
                per_direction={},
                fit_seconds=0.0,
                regressor={"skipped": f"{len(tr)} training / {len(te)} test scans"},
            )
            reps.append(rec)
            continue
        t0 = time.perf_counter()
        model = m.make_regressor(settings, seed + r, pitch)
        model.fit(X[pos[tr]], angle[tr], groups=fast[tr])
        pred = np.asarray(model.predict(X[pos[te]]), dtype=np.float64).reshape(-1)
        rec["fit_seconds"] = round(time.perf_counter() - t0, 3)
        rec["regressor"] = _regressor_info(model)
        met = compute_metrics(angle[te], pred, pitch_mm=pitch)
        rec["metrics"] = met.to_dict()
        e = pred - angle[te]
        at, dt = angle[te], direction[te]
        rec["per_state"] = {
            str(int(a)): {"n": int((at == a).sum()), "rmse_states": _rmse(e[at == a]) / 45}
            for a in ANGLES_DEG
            if (at == a).any()
        }
        rec["per_direction"] = {
            d: {"n": int((dt == d).sum()), "rmse_states": _rmse(e[dt == d]) / 45}
            for d in ("tighten", "loosen")
            if (dt == d).any()
        }
        sigma = model_uncertainty_deg(model)
        rec["uncertainty_deg"] = sigma
        if sigma is not None:
            rec["coverage_2sigma"] = float(np.mean(np.abs(pred - angle[te]) <= 2.0 * sigma))
            rec["coverage_2sigma_vs_true"] = (
                float(np.mean(np.abs(pred - true_angle[te]) <= 2.0 * sigma))
                if np.isfinite(true_angle[te]).all()
                else None
            )
        low_conf = sigma is not None and sigma > LOW_CONFIDENCE_STATES * 45.0
        rec["low_confidence"] = bool(low_conf)
        bound = model_error_bound_deg(model)
        unbounded = bound is not None and bound > BIG_ERROR_STATES * 45.0
        rec["error_bound_deg"], rec["unbounded"] = bound, bool(unbounded)
        # Per prediction, whatever the model's overall confidence (``ambiguity``): a feature value
        # the training set saw at states far apart (a folded signal), or a scan unlike every
        # training scan (another fastener type or vehicle).
        chk = neighbour_check(X[pos[tr]], angle[tr], X[pos[te]])
        amb, novel = chk.ambiguous, chk.novel
        rec["n_ambiguous"], rec["n_novel"] = int(amb.sum()), int(novel.sum())
        reps.append(rec)
        for j, i in enumerate(te):
            rows.append(
                [
                    r,
                    items[i].scan_id,
                    items[i].fastener,
                    float(angle[i]),
                    items[i].direction,
                    items[i].repeat,
                    float(pred[j]),
                    None if not math.isfinite(true_angle[i]) else float(true_angle[i]),
                    bool(low_conf),
                    bool(amb[j]),
                    round(float(chk.spread_deg[j]), 2),
                    bool(novel[j]),
                    bool(unbounded),
                ]
            )
        if on_fit is not None:
            on_fit(entry.name, r, len(splits))

    # summaries
    scored = [rp for rp in reps if rp["metrics"]["n"]]
    summary: dict[str, Any] = {}
    for key in ("rmse_states", "rmse_deg", "rmse_mm", "mae_deg", "within_half_state"):
        summary[key] = _stats([rp["metrics"][key] for rp in scored])
    if scored:
        rs = [rp["metrics"]["rmse_states"] for rp in scored]
        summary["best_repetition"] = int(scored[int(np.argmin(rs))]["rep"])
        summary["worst_repetition"] = int(scored[int(np.argmax(rs))]["rep"])
    else:
        summary["best_repetition"] = summary["worst_repetition"] = None
    P = np.array([[row[3], row[6], np.nan if row[7] is None else row[7]] for row in rows], np.float64).reshape(-1, 3)
    dirs = np.array([row[4] for row in rows])
    pooled = compute_metrics(P[:, 0], P[:, 1], pitch_mm=pitch).to_dict()
    has_true = len(P) and np.isfinite(P[:, 2]).all()
    pooled_true = compute_metrics(P[:, 2], P[:, 1], pitch_mm=pitch).to_dict() if has_true else None
    err = P[:, 1] - P[:, 0]
    per_state = []
    for a in ANGLES_DEG:
        sel = P[:, 0] == a
        per_rep = [rp["per_state"][str(a)]["rmse_states"] for rp in scored if str(a) in rp["per_state"]]
        st = _stats(per_rep)
        per_state.append(
            {
                "state": a // 45 + 1,
                "angle_deg": a,
                "n": int(sel.sum()),
                "rmse_states_pooled": _rmse(err[sel]) / 45,
                "rmse_deg_pooled": _rmse(err[sel]),
                "rmse_states_mean": st["mean"],
                "rmse_states_std": st["std"],
                "bias_deg_pooled": float(err[sel].mean()) if sel.any() else float("nan"),
            }
        )
    per_direction = {}
    for d in ("tighten", "loosen"):
        sel = dirs == d
        if not sel.any():
            continue
        st = _stats([rp["per_direction"][d]["rmse_states"] for rp in scored if d in rp["per_direction"]])
        per_direction[d] = {
            "n": int(sel.sum()),
            "rmse_states_pooled": _rmse(err[sel]) / 45,
            "rmse_deg_pooled": _rmse(err[sel]),
            "rmse_states_mean": st["mean"],
            "rmse_states_std": st["std"],
            "bias_deg_pooled": float(err[sel].mean()),
        }
    # Large errors and whether the scan carried a flag: a confident wrong number is the failure
    # that matters in the field (a flagged one is looked at).
    flagged_items = table.flags.get(entry.spec, {})
    big = [row for row in rows if abs(row[6] - row[3]) > BIG_ERROR_STATES * 45.0]
    item_of = {it.scan_id: i for i, it in enumerate(items)}
    unflagged = [row for row in big if item_of[row[1]] not in flagged_items and not any(row[k] for k in (8, 9, 11, 12))]
    covs = [rp["coverage_2sigma"] for rp in reps if rp.get("coverage_2sigma") is not None]
    big_errors = {
        "threshold_states": BIG_ERROR_STATES,
        "n": len(big),
        "unflagged": len(unflagged),
        "n_flagged_predictions": sum(1 for row in rows if item_of[row[1]] in flagged_items),
        "n_low_confidence_predictions": sum(1 for row in rows if row[8]),
        "n_ambiguous_predictions": sum(1 for row in rows if row[9]),
        "n_novel_predictions": sum(1 for row in rows if row[11]),
        "n_unbounded_predictions": sum(1 for row in rows if row[12]),
        "unflagged_examples": [f"{row[1]}: label {row[3]:.0f}, predicted {row[6]:.1f} deg" for row in unflagged[:5]],
    }
    return _nan_to_none(
        {
            "description": m.description,
            "big_errors": big_errors,
            "calibration": {
                "coverage_2sigma_mean": float(np.mean(covs)) if covs else None,
                "uncertainty_deg_mean": float(
                    np.mean([rp["uncertainty_deg"] for rp in reps if rp.get("uncertainty_deg") is not None])
                )
                if covs
                else None,
            },
            "spec": {"method": entry.spec.method, "k": entry.cfg.normals.k, "p": entry.cfg.features.p},
            "n_features": int(X.shape[1]) if X.size else 0,
            "n_scans_valid": int(valid.sum()),
            "n_scans_failed": int(len(items) - valid.sum()),
            "failures": fails.to_dict(),
            "summary": summary,
            "pooled": pooled,
            "pooled_vs_true_angle": pooled_true,
            "per_state": per_state,
            "per_direction": per_direction,
            "repetitions": reps,
            "predictions": {
                "columns": [
                    "rep",
                    "scan_id",
                    "fastener",
                    "angle_deg",
                    "direction",
                    "repeat",
                    "pred_deg",
                    "true_angle_deg",
                    "low_confidence",
                    "ambiguous",
                    "neighbour_spread_deg",
                    "novel",
                    "unbounded",
                ],
                "rows": rows,
            },
            "paper_rmse_states": m.paper_rmse_states,
        }
    )


def evaluate_table(
    table: FeatureTable,
    entries: Sequence[MethodEntry],
    protocol: Protocol,
    settings: TrainingSettings,
    *,
    on_fit: Callable[[str, int, int], None] | None = None,
) -> dict[str, Any]:
    """Evaluate several methods on the same splits.

    Returns:
        ``{"protocol": {...}, "regression": {...}, "methods": {name: ...}}`` (the schema's parts).
    """
    groups = [it.fastener for it in table.items]
    splits = protocol.splits(groups)
    fast = np.asarray(groups)
    out = {
        "protocol": {
            **asdict(protocol),
            "repetitions": len(splits),
            "splits": [
                {"rep": r, "test_fasteners": sorted(set(fast[te].tolist()))} for r, (_, te) in enumerate(splits)
            ],
        },
        "regression": settings.regression_json(),
        "methods": {},
    }
    for e in entries:
        out["methods"][e.name] = evaluate_method(table, e, splits, settings, seed=protocol.seed, on_fit=on_fit)
    return out


__all__ = [
    "FORMAT",
    "MethodEntry",
    "PAPER_TABLE3_STATES",
    "PAPER_TABLE4_STATES",
    "Protocol",
    "evaluate_method",
    "evaluate_table",
]
