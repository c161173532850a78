"""The template check: does a template crop real scans of its fastener type right? (no file I/O)

Per scan, the pipeline runs with the template and its results are read against what a good
template gives (``report`` loads the scans and writes the report and the crop images):

* **registration**: fitness and inlier RMSE of the template's registration points -- the
  surfaces the camera sees (``visibility``) -- against the scan, yaw and tilt off nominal (and,
  with the true pose of a synthetic scan, the error);
* **regions**: the points each removal region removed (one that removed nothing is misplaced);
* **rod**: the points that survive every crop (full resolution) and after thinning;
* **leakage**: part points in the rod set -- rod points within ``core.checks.LEAK_MM`` of a
  template part's surface, at full resolution, as a fraction of that part's points in the scan
  (the part's region's count plus the leaked ones). A template that lets 1 % of the
  insulation block into the rod set fails here (``PART_LEAK_FAIL``) instead of giving a wrong
  arch gap downstream;
* **off-clip points**: rod points far from the template's nominal clip centerline
  (``OFF_CLIP_MM``): what no part's leak test sees (the rail foot when its region is missing);
* **coverage** of the nominal clip centerline by the measured one, the **bolt-top plane**'s
  inliers and RMS, the **checks** stage's verdict (``core.checks``: its limits come from the
  template).

Each scan gets pass / warn / fail with the reasons; the template's status is its worst scan's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from cpd_viewer.core.checks import leaked
from cpd_viewer.core.geometry import to_frame
from cpd_viewer.types import Points, Transform, invert_transform

PART_LEAK_FAIL = 0.002
"""A part of which more than this fraction of its scanned points ends in the rod set fails the scan
(the leak test sees a part's visible surface, not its steep walls: 1 % of the block let through
shows as 0.3-0.5 %)."""
PART_LEAK_WARN_POINTS = 5
"""... a part with at least this many leaked points warns."""
OFF_CLIP_MM = 6.0
"""A rod point farther than a bar radius + this from the template's nominal clip centerline is
not the clip (the clip bends and sinks by ~3 mm, is placed within ~1.5 mm): the rail, the slab,
a part with no removal region."""
OFF_CLIP_FAIL, OFF_CLIP_WARN = 0.01, 0.001
"""Fraction of the rod points off the clip that fails / warns."""
FITNESS_WARN = 0.95
"""Registration fitness below this warns (template points the scan does not have)."""
TRUTH_WARN_MM, TRUTH_WARN_DEG = 0.1, 0.1
TRUTH_FAIL_MM, TRUTH_FAIL_DEG = 1.0, 1.0
"""Registration error against a known true pose that warns / fails (mm, degrees)."""

_RANK = {"pass": 0, "warn": 1, "fail": 2}


@dataclass(frozen=True)
class CropView:
    """What the crop images draw (template frame, mm)."""

    points: Points
    """(N, 3) the scan's points around the fastener (preprocessed, in the grown ROI)."""
    region: npt.NDArray[np.int64]
    """(N,) index of the removal region that holds each point (-1: none)."""
    rod: Points
    """(R, 3) full-resolution rod points."""
    leaked: Points
    """(L, 3) rod points on template parts."""
    bolt_top: Points
    """(B, 3) points the bolt-top plane was fitted to."""


@dataclass(frozen=True)
class ScanCheck:
    """The template check of one scan."""

    scan: str
    status: str
    """'pass', 'warn' or 'fail'."""
    reasons: tuple[str, ...]
    """Why it is not 'pass' (failures first)."""
    metrics: dict[str, Any]
    """JSON-able numbers: registration, regions, rod, leakage, coverage, plane, stages."""
    view: CropView | None = field(default=None, repr=False, compare=False)
    T_scan_template: Transform | None = field(default=None, repr=False, compare=False)
    """The registered pose (None when registration did not run)."""

    def to_json(self) -> dict[str, Any]:
        """The report's entry."""
        return {"scan": self.scan, "status": self.status, "reasons": list(self.reasons), **self.metrics}


@dataclass(frozen=True)
class TemplateCheck:
    """The template check over scans."""

    template: str
    template_path: str | None
    config_hash: str
    scans: tuple[ScanCheck, ...]

    @property
    def status(self) -> str:
        """The worst scan's status ('pass' with no scans)."""
        return max((s.status for s in self.scans), key=_RANK.__getitem__, default="pass")

    def counts(self) -> dict[str, int]:
        """Scans per status."""
        return {k: sum(s.status == k for s in self.scans) for k in _RANK}

    def lines(self) -> list[str]:
        """One line per scan and a summary line (the command's output)."""
        out = []
        for s in self.scans:
            m = s.metrics
            reg, leak = m.get("registration", {}), m.get("leakage", {})
            out.append(
                f"{s.status.upper():4}  {s.scan}: fitness {reg.get('fitness', float('nan')):.3f}, "
                f"RMSE {reg.get('rmse_mm', float('nan')):.3f} mm, rod {m.get('rod', {}).get('points_full', 0)}"
                f" points, leaked {leak.get('points_full', 0)}, coverage "
                f"{m.get('coverage', {}).get('fraction', float('nan')):.0%}"
                + ("".join(f"\n      - {r}" for r in s.reasons))
            )
        c = self.counts()
        out.append(
            f"template {self.template!r}: {self.status} ({c['pass']} pass, {c['warn']} warn, {c['fail']} fail "
            f"of {len(self.scans)} scans)"
        )
        return out

    def to_json(self) -> dict[str, Any]:
        """``report.json``."""
        return {
            "format": "cpd_viewer.template_check/1",
            "template": self.template,
            "template_path": self.template_path,
            "config_hash": self.config_hash,
            "status": self.status,
            "counts": self.counts(),
            "scans": [s.to_json() for s in self.scans],
        }


def _rot_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def _f(x: Any, nd: int = 4) -> Any:
    if isinstance(x, (float, np.floating)):
        return None if not math.isfinite(float(x)) else round(float(x), nd)
    return x


def _view(res, template, T: Transform) -> CropView:
    """The crop images' points: the preprocessed scan around the fastener, template frame."""
    pre, crop = res.preprocess, res.crop
    p = to_frame(T, pre.points)
    roi = template.roi.grown(10.0)
    keep = roi.contains(p)
    p = p[keep]
    region = np.full(len(p), -1, np.int64)
    for i, r in enumerate(template.crop_boxes):
        free = region < 0
        if free.any():
            inside = r.contains(p[free])
            region[np.flatnonzero(free)[inside]] = i
    rod = to_frame(T, pre.source[crop.rod_index]) if crop is not None else np.zeros((0, 3))
    top = to_frame(T, crop.bolt_top_points) if crop is not None else np.zeros((0, 3))
    return CropView(p, region, rod, np.zeros((0, 3)), top)


def check_scan(
    template, scan, cfg=None, *, name: str = "scan", T_true: Transform | None = None, keep_view: bool = True
) -> ScanCheck:
    """The template check of one scan.

    Args:
        template: The template.
        scan: A ``Scan`` (or (N, 3) scan-frame points), mm.
        cfg: Pipeline config (default ``PipelineConfig()``).
        name: The scan's name in the report.
        T_true: The true ``T_scan_template`` (synthetic scans): registration errors are reported.
        keep_view: Keep the points the crop images draw.
    """
    from cpd_viewer.config import PipelineConfig
    from cpd_viewer.pipeline import run_pipeline

    res = run_pipeline(scan, template, cfg or PipelineConfig())
    return check_result(template, res, name=name, T_true=T_true, keep_view=keep_view)


def check_result(
    template, res, *, name: str = "scan", T_true: Transform | None = None, keep_view: bool = True
) -> ScanCheck:
    """The template check of a pipeline result ``res`` of ``template`` (``check_scan`` without the run)."""
    from cpd_viewer.pipeline import plausibility_limits

    fails: list[str] = []
    warns: list[str] = []
    m: dict[str, Any] = {"stages": res.stage_status(), "failed_stage": res.failed_stage}
    for d in res.diagnostics():
        for msg in d.messages:
            (fails if d.status == "fail" else warns).append(f"{d.stage}: {msg}")
    reg = res.registration
    view = None
    if reg is not None:
        m["registration"] = {
            "fitness": _f(reg.fitness),
            "rmse_mm": _f(reg.rmse),
            "yaw_deg": _f(reg.yaw_deg),
            "tilt_deg": _f(reg.tilt_deg),
            "offset_mm": _f(reg.correction_from_nominal_mm, 3),
            "method": reg.method,
            "template_points": len(reg.aligned),
        }
        if reg.ok and reg.fitness < FITNESS_WARN:
            warns.append(
                f"registration: fitness {reg.fitness:.3f} < {FITNESS_WARN}: template points the scan does "
                "not have (surfaces it cannot see? another fastener type?)"
            )
        if T_true is not None:
            dT = invert_transform(np.asarray(T_true, float)) @ reg.T_scan_template
            err_mm, err_deg = float(np.linalg.norm(dT[:3, 3])), _rot_deg(dT[:3, :3])
            m["registration"]["error_vs_truth"] = {"mm": _f(err_mm), "deg": _f(err_deg)}
            if err_mm > TRUTH_FAIL_MM or err_deg > TRUTH_FAIL_DEG:
                fails.append(f"registration: {err_mm:.3f} mm / {err_deg:.3f} deg off the true pose")
            elif err_mm > TRUTH_WARN_MM or err_deg > TRUTH_WARN_DEG:
                warns.append(
                    f"registration: {err_mm:.3f} mm / {err_deg:.3f} deg off the true pose "
                    f"(> {TRUTH_WARN_MM} mm / {TRUTH_WARN_DEG} deg)"
                )
    crop, pre = res.crop, res.preprocess
    if crop is not None and reg is not None and pre is not None:
        T = reg.T_scan_template
        m["regions"] = {"removed": {k: int(v) for k, v in crop.removed.items()}, "roi_points": int(crop.n_roi)}
        m["rod"] = {
            "points_full": int(crop.rod_points_full),
            "points": len(crop.rod_points),
            "isolated_dropped": int(crop.n_isolated),
        }
        rod_full = to_frame(T, pre.source[crop.rod_index])
        lk = leaked(rod_full, plausibility_limits(template))
        by_part = {k: len(v) for k, v in lk.items()}
        idx = np.unique(np.concatenate(list(lk.values()))) if lk else np.zeros(0, np.int64)
        frac_of_part = {}
        for part, n in by_part.items():
            total = n + int(crop.removed.get(part, 0))
            frac_of_part[part] = n / total if total else 0.0
            if frac_of_part[part] > PART_LEAK_FAIL:
                fails.append(
                    f"leakage: {n} points of the {part} ({frac_of_part[part]:.1%} of its {total} scanned "
                    f"points) survive the crops into the rod set: its removal region is too small or misplaced"
                )
            elif n >= PART_LEAK_WARN_POINTS:
                warns.append(f"leakage: {n} points of the {part} ({frac_of_part[part]:.2%}) survive the crops")
        m["leakage"] = {
            "points_full": len(idx),
            "by_part_full": by_part,
            "fraction_of_part": {k: _f(v, 6) for k, v in frac_of_part.items()},
            "fraction_of_rod": _f(len(idx) / max(len(rod_full), 1), 6),
        }
        cl = template.parts.get("rod_centerline")
        if cl is not None and len(cl) > 1 and len(rod_full):
            from .tube import distance_to_polyline

            off = distance_to_polyline(rod_full, np.asarray(cl, float)) > template.rod_radius_mm + OFF_CLIP_MM
            frac_off = float(off.mean())
            m["rod"]["off_clip"] = int(off.sum())
            m["rod"]["off_clip_fraction"] = _f(frac_off, 6)
            msg = (
                f"rod: {int(off.sum())} rod points ({frac_off:.1%}) lie more than {OFF_CLIP_MM:g} mm off the clip's "
                "nominal surface: something the removal regions do not cover (a missing or misplaced region?)"
            )
            if frac_off > OFF_CLIP_FAIL:
                fails.append(msg)
            elif frac_off > OFF_CLIP_WARN:
                warns.append(msg)
        if res.checks is not None:
            m["leakage"]["checks_stage"] = {
                "points": int(res.checks.leaked_points),
                "fraction": _f(res.checks.leak_fraction, 6),
            }
        if keep_view:
            v = _view(res, template, T)
            view = CropView(v.points, v.region, v.rod, rod_full[idx], v.bolt_top)
    if res.checks is not None:
        m["coverage"] = {
            "fraction": _f(res.checks.coverage),
            "vs_template": _f(res.checks.diagnostics.metrics.get("coverage_vs_template", float("nan"))),
        }
        m["bolt_top_z_mm"] = _f(res.checks.bolt_top_z_mm)
    if res.plane is not None:
        m["plane"] = {
            "inliers": len(res.plane.inliers),
            "points": int(res.plane.n_points),
            "rms_mm": _f(res.plane.rms_mm),
            "tilt_deg": _f(res.plane.tilt_deg),
        }
    status = "fail" if fails else "warn" if warns else "pass"
    return ScanCheck(
        name,
        status,
        tuple(dict.fromkeys(fails + warns)),
        m,
        view if keep_view else None,
        None if reg is None else reg.T_scan_template,
    )


def check_scans(
    template, scans: list[tuple[str, Any, Transform | None]], cfg=None, keep_view: bool = True
) -> TemplateCheck:
    """The template check of (name, scan, true pose or None) triples."""
    from cpd_viewer.config import PipelineConfig, config_hash

    cfg = cfg or PipelineConfig()
    out = tuple(check_scan(template, s, cfg, name=n, T_true=T, keep_view=keep_view) for n, s, T in scans)
    return TemplateCheck(template.name, None if template.path is None else str(template.path), config_hash(cfg), out)


__all__ = [
    "FITNESS_WARN",
    "OFF_CLIP_FAIL",
    "OFF_CLIP_MM",
    "OFF_CLIP_WARN",
    "PART_LEAK_FAIL",
    "PART_LEAK_WARN_POINTS",
    "CropView",
    "ScanCheck",
    "TemplateCheck",
    "check_result",
    "check_scan",
    "check_scans",
]
