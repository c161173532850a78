"""``cpd-viewer extract SCAN``: run the CPD pipeline on one scan, print per-stage diagnostics,
write features + diagnostics + the effective config as JSON.

Exit status: 0 features extracted; 1 bad input (one-line error); 3 a pipeline stage failed
(the JSON is still written, with ``ok: false`` and the failing stage's reason).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from cpd_viewer.commands import add_pipeline_options, pipeline_config_from_args

EXIT_STAGE_FAILED = 3


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "extract",
        help="run the CPD pipeline on a scan and write its features",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("scan", help="scan file (PLY, PCD, XYZ/TXT/CSV, NPY/NPZ, LAS/LAZ)")
    p.add_argument("--template", help="template directory (default: the shipped WJ-8)")
    p.add_argument("--units", default="auto", help="units of the scan file: auto (from the extent), mm, m, ...")
    p.add_argument("--json", dest="json_out", help="write features and diagnostics to this JSON file")
    add_pipeline_options(p)
    p.set_defaults(func=run)


def write_json_atomic(path: str | os.PathLike[str], data: dict) -> Path:
    """Write JSON atomically (``cpd_viewer.atomic``)."""
    from cpd_viewer.atomic import write_json

    return write_json(path, data)


def format_stage_table(result) -> str:
    """Human-readable per-stage lines: status, time, the key metrics, messages."""
    keys = {
        "preprocess": ("n_input", "n_roi", "n_flying", "n_kept"),
        "registration": ("fitness", "rmse_mm", "iterations", "converged", "coarse_yaw_deg", "correction_mm"),
        "crop": ("n_roi", "rod_points_full", "rod_points", "bolt_top_points", "removed"),
        "normals": ("k", "median_surface_variation", "consistency", "facing_camera"),
        "centerline": ("n_points", "n_outliers", "refine_median_change_deg"),
        "plane": ("n_inliers", "rms_mm", "tilt_deg"),
        "features": ("p", "min_mm", "median_mm", "max_mm"),
    }
    lines = []
    status = result.stage_status()
    for stage in keys:
        st = status[stage]
        r = getattr(result, stage)
        if r is None:
            lines.append(f"  {stage:<12} {st}")
            continue
        m = r.diagnostics.metrics
        parts = []
        for k in keys[stage]:
            if k in m:
                v = m[k]
                parts.append(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}")
        t = result.timings_ms.get(stage, 0.0)
        lines.append(f"  {stage:<12} {st:<5} {t:7.1f} ms  " + " ".join(parts))
        for msg in r.diagnostics.messages:
            lines.append(f"  {'':<12} {'':<5} {'':>10}  - {msg}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from cpd_viewer.config import config_to_dict
    from cpd_viewer.io import load_scan
    from cpd_viewer.pipeline import run_pipeline
    from cpd_viewer.template import load_template

    cfg = pipeline_config_from_args(args)
    template = load_template(args.template)
    scan = load_scan(args.scan, units=args.units)
    result = run_pipeline(scan, template, cfg)
    print(
        f"scan      {args.scan}: {scan.format}, {scan.n_points} points"
        + (f" ({scan.organized_shape[0]}x{scan.organized_shape[1]} grid)" if scan.organized_shape else "")
        + f", {scan.n_nonfinite} NaN/inf dropped, units {scan.units_reason}"
    )
    print(f"template  {template.name} ({template.path})")
    print(f"config    {result.config_hash} (k={cfg.normals.k}, p={cfg.features.p})")
    print(format_stage_table(result))
    print(f"  {'total':<12} {'':<5} {result.timings_ms.get('total', sum(result.timings_ms.values())):7.1f} ms")
    if args.json_out:
        data = {
            "scan": str(args.scan),
            "units": {"in_file": scan.units_in_file, "reason": scan.units_reason, "scale_to_mm": scan.scale_to_mm},
            "n_points": scan.n_points,
            "n_nonfinite": scan.n_nonfinite,
            **result.summary(),
            "pipeline": config_to_dict(cfg),
            "features": result.features.features.tolist() if result.ok and result.features is not None else None,
        }
        write_json_atomic(args.json_out, data)
        print(f"wrote     {args.json_out}")
    if not result.ok:
        print(f"error: {args.scan}: {result.failed_stage} failed: {result.error}", file=sys.stderr)
        return EXIT_STAGE_FAILED
    return 0
