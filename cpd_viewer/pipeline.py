"""``run_pipeline(scan, template, cfg) -> PipelineResult``: the CPD method as inspectable stages.

preprocess -> registration -> crop -> normals -> centerline -> plane -> features -> checks. Each
stage is a pure function in ``cpd_viewer.core`` returning a frozen result with diagnostics; a
stage that fails stops the run with ``failed_stage`` and its message, never a garbage feature
vector. The last stage checks that what was measured is physically possible for the template's
fastener (``core.checks``: leaked part points, coverage of the clip, the bolt top's height).

``previous=`` re-runs only what a config change affects (what the k and p sliders do): stages
whose config and inputs are unchanged are reused, and a k change reuses the neighbour lists.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from cpd_viewer.config import PipelineConfig, RegistrationConfig, config_hash
from cpd_viewer.core.centerline import CenterlineResult, extract_centerline
from cpd_viewer.core.checks import ChecksResult, Limits, check_plausibility
from cpd_viewer.core.crop import CropBox, CropResult, crop
from cpd_viewer.core.diagnostics import Diagnostics
from cpd_viewer.core.features import FeaturesResult, cpd_features
from cpd_viewer.core.normals import NormalsResult, estimate_normals
from cpd_viewer.core.plane import PlaneResult, fit_plane_msac
from cpd_viewer.core.preprocess import PreprocessResult, preprocess
from cpd_viewer.core.regions import Region
from cpd_viewer.core.registration import RegistrationModel, RegistrationResult, prepare_model, register
from cpd_viewer.jsonable import jsonable
from cpd_viewer.scan import Scan
from cpd_viewer.template import Template
from cpd_viewer.types import Points, Transform, as_points

STAGES = ("preprocess", "registration", "crop", "normals", "centerline", "plane", "features", "checks")
"""Stage names in run order (also the ``PipelineConfig`` section of each, except 'crop' and 'checks')."""

# Which config sections each stage's output depends on (its own and everything upstream).
_DEPENDS = {
    "preprocess": ("preprocess",),
    "registration": ("preprocess", "registration"),
    "crop": ("preprocess", "registration", "crop"),
    "normals": ("preprocess", "registration", "crop", "normals"),
    "centerline": ("preprocess", "registration", "crop", "normals", "centerline"),
    "plane": ("preprocess", "registration", "crop", "plane"),
    "features": ("preprocess", "registration", "crop", "normals", "centerline", "plane", "features"),
    "checks": ("preprocess", "registration", "crop", "normals", "centerline", "plane", "features"),
}


@dataclass(frozen=True)
class PipelineResult:
    """Every stage's result (None where the run stopped before it)."""

    config: PipelineConfig
    template_name: str
    scan_fingerprint: str
    preprocess: PreprocessResult | None = None
    registration: RegistrationResult | None = None
    crop: CropResult | None = None
    normals: NormalsResult | None = None
    centerline: CenterlineResult | None = None
    plane: PlaneResult | None = None
    features: FeaturesResult | None = None
    checks: ChecksResult | None = None
    failed_stage: str | None = None
    error: str | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)
    reused: tuple[str, ...] = ()
    """Stages taken unchanged from ``previous``."""

    @property
    def ok(self) -> bool:
        return self.failed_stage is None and self.features is not None and self.checks is not None

    @property
    def feature_vector(self) -> npt.NDArray[np.float64]:
        """(p,) features; raises ``ValueError`` naming the failed stage when the run failed."""
        if not self.ok or self.features is None:
            raise ValueError(f"no features: {self.failed_stage} failed: {self.error}")
        return self.features.features

    @property
    def config_hash(self) -> str:
        return config_hash(self.config)

    def diagnostics(self) -> list[Diagnostics]:
        """Diagnostics of the stages that ran, in order."""
        out = []
        for name in STAGES:
            r = getattr(self, name)
            if r is not None:
                out.append(r.diagnostics)
        return out

    def stage_status(self) -> dict[str, str]:
        """'pass' | 'warn' | 'fail' | 'skipped' per stage."""
        return {n: (getattr(self, n).diagnostics.status if getattr(self, n) is not None else "skipped") for n in STAGES}

    def summary(self) -> dict:
        """A JSON-able digest: status, messages and metrics per stage, timings."""
        stages = {}
        for d in self.diagnostics():
            stages[d.stage] = {"status": d.status, "messages": list(d.messages), "metrics": _jsonable(d.metrics)}
        reg = self.registration
        return {
            "ok": self.ok,
            "failed_stage": self.failed_stage,
            "error": self.error,
            "template": self.template_name,
            "config_hash": self.config_hash,
            "stages": stages,
            "T_scan_template": reg.T_scan_template.tolist() if reg is not None else None,
            "timings_ms": {k: round(v, 3) for k, v in self.timings_ms.items()},
        }


def _jsonable(x):
    return jsonable(x)


def scan_fingerprint(points: Points) -> str:
    """A cheap identity of a point array (size + a strided sample), for stage reuse."""
    h = hashlib.sha1(str(points.shape).encode())
    h.update(np.ascontiguousarray(points[:: max(1, len(points) // 2000)]).tobytes())
    return h.hexdigest()[:16]


_MODELS: dict[tuple[int, int], tuple[Template, RegistrationModel]] = {}


def registration_model(template: Template, cfg: RegistrationConfig) -> RegistrationModel:
    """The template prepared for ``register`` (cached per template object and point budget)."""
    key = (id(template), cfg.template_points)
    hit = _MODELS.get(key)
    if hit is not None and hit[0] is template:
        return hit[1]
    parts = template.parts
    axis = template.axis_part or ("bolt" if "bolt" in parts else None)
    plane = template.plane_part or ("base_plate" if "base_plate" in parts else None)
    model = prepare_model(
        parts,
        template.registration_parts,
        axis_part=axis,
        plane_part=plane,
        axis_travel_mm=template.thread_pitch_mm * template.max_angle_deg / 360.0,
        template_points=cfg.template_points,
        bolt_top_box=(template.bolt_top_box.min, template.bolt_top_box.max),
    )
    if len(_MODELS) > 8:
        _MODELS.clear()
    _MODELS[key] = (template, model)
    return model


_LIMITS: dict[int, tuple[Template, Limits]] = {}


def plausibility_limits(template: Template) -> Limits:
    """What ``template``'s fastener allows (``core.checks``), derived from its parts, regions
    and constants (cached per template object)."""
    hit = _LIMITS.get(id(template))
    if hit is not None and hit[0] is template:
        return hit[1]
    parts = template.parts
    travel = template.thread_pitch_mm * template.max_angle_deg / 360.0 + 0.5  # + preload / setting error
    fixed: dict[str, Points] = {
        n: np.asarray(parts[n], float) for n in ("insulation_block", "base_plate", "bolt") if n in parts
    }
    axis = template.axis_part or ("bolt" if "bolt" in parts else None)
    top = float(np.max(parts[axis][:, 2])) if axis is not None and axis in parts and len(parts[axis]) else None
    nominal = parts.get("rod_centerline")
    expected_cov, above = 1.0, 0.0
    if nominal is not None and len(nominal) > 1:
        nominal = np.asarray(nominal, float)
        # The part of the nominal clip a scan can show: inside the ROI, outside every removal
        # region (under the washer, behind the bolt: hidden or cropped).
        hidden = np.zeros(len(nominal), bool)
        for r in template.crop_boxes:
            hidden |= r.contains(nominal)
        inside = template.roi.contains(nominal)
        expected_cov = float(max((inside & ~hidden).mean(), 0.05))
        if top is not None:
            above = float((nominal[:, 2] > top).mean())
    else:
        nominal = None
    lim = Limits(
        part_points=fixed,
        travel_mm=travel,
        bolt_top_z_mm=top,
        nominal_centerline=nominal,
        expected_coverage=expected_cov,
        expected_above_top=above,
    )
    if len(_LIMITS) > 8:
        _LIMITS.clear()
    _LIMITS[id(template)] = (template, lim)
    return lim


def bolt_top_height(T_scan_template: Transform, plane: PlaneResult) -> float:
    """Height of the fitted bolt-top plane above the base plate at the bolt axis (template z, mm)."""
    up = T_scan_template[:3, 2]
    denom = float(plane.normal @ up)
    if abs(denom) < 1e-6:
        return float("nan")
    return float(-(plane.normal @ T_scan_template[:3, 3] + plane.offset) / denom)


def _boxes(tpl: Template) -> tuple[CropBox, tuple[Region, ...], Region]:
    roi = CropBox("roi", tpl.roi.min, tpl.roi.max)
    return roi, tuple(tpl.crop_boxes), tpl.bolt_top_box


def block_top_box(tpl: Template) -> CropBox | None:
    """The template's insulation-block top box (``midpoint_gap.block_top_box``, template frame)
    whose points the descriptors measure the arch gap to; the crop stage lists them in its pass."""
    box = (tpl.midpoint_gap or {}).get("block_top_box")
    if box is None:
        return None
    lo, hi = np.asarray(box["min"], float), np.asarray(box["max"], float)
    return CropBox("block_top", lo, hi) if lo.shape == hi.shape == (3,) and bool((lo < hi).all()) else None


def run_pipeline(
    scan: Scan | npt.ArrayLike,
    template: Template,
    cfg: PipelineConfig | None = None,
    *,
    previous: PipelineResult | None = None,
    stop_after: str | None = None,
) -> PipelineResult:
    """Run the CPD pipeline on one scan.

    Args:
        scan: a ``Scan`` (organized scans use their pixel grid) or (N, 3) scan-frame points, mm.
        template: the fastener template (``load_template()``).
        cfg: the pipeline config (defaults when None).
        previous: an earlier result on the same scan and template; unchanged stages are reused.
        stop_after: a stage name to stop after (e.g. 'registration').
    """
    cfg = cfg or PipelineConfig()
    if isinstance(scan, Scan):
        pts, shape, pix = scan.points, scan.organized_shape, scan.pixel_index
    else:
        pts, shape, pix = as_points(scan, "scan points"), None, None
    fp = scan_fingerprint(pts)
    reusable = previous is not None and previous.scan_fingerprint == fp and previous.template_name == template.name

    def same(stage: str) -> bool:
        return (
            previous is not None
            and reusable
            and all(getattr(previous.config, s) == getattr(cfg, s) for s in _DEPENDS[stage])
            and getattr(previous, stage) is not None
        )

    # stage name -> that stage's result: the types are PipelineResult's fields of the same names
    out: dict[str, Any] = {}
    timings: dict[str, float] = {}
    reused: list[str] = []
    roi, boxes, top = _boxes(template)

    def finish(failed: str | None = None, error: str | None = None) -> PipelineResult:
        return PipelineResult(
            config=cfg,
            template_name=template.name,
            scan_fingerprint=fp,
            failed_stage=failed,
            error=error,
            timings_ms=timings,
            reused=tuple(reused),
            **out,
        )

    for stage in STAGES:
        if same(stage):
            out[stage] = getattr(previous, stage)
            reused.append(stage)
            timings[stage] = 0.0
        else:
            t0 = time.perf_counter()
            res: Any
            if stage == "preprocess":
                res = preprocess(
                    pts,
                    roi.min,
                    roi.max,
                    template.nominal_T_scan_template,
                    cfg.preprocess,
                    organized_shape=shape,
                    pixel_index=pix,
                    sample_points=cfg.registration.scan_points,
                )
            elif stage == "registration":
                pre: PreprocessResult = out["preprocess"]
                res = register(
                    pre.thinned(cfg.registration.scan_points),
                    registration_model(template, cfg.registration),
                    template.nominal_T_scan_template,
                    cfg.registration,
                )
            elif stage == "crop":
                pre = out["preprocess"]
                reg: RegistrationResult = out["registration"]
                res = crop(
                    pre.source,
                    reg.T_scan_template,
                    roi,
                    boxes,
                    top,
                    cfg.crop,
                    index=pre.index,
                    collect=block_top_box(template),
                )
            elif stage == "normals":
                cropped: CropResult = out["crop"]
                cache = None
                if previous is not None and previous.normals is not None and previous.crop is cropped:
                    cache = previous.normals.neighbors
                res = estimate_normals(cropped.rod_points, cfg.normals, neighbors=cache)
            elif stage == "centerline":
                cropped = out["crop"]
                nres: NormalsResult = out["normals"]
                res = extract_centerline(
                    cropped.rod_points,
                    nres.normals,
                    template.rod_radius_mm,
                    cfg.centerline,
                    neighbors=nres.neighbors,
                    k=nres.k,
                )
            elif stage == "plane":
                reg, cropped = out["registration"], out["crop"]
                res = fit_plane_msac(cropped.bolt_top_points, cfg.plane, up=reg.T_scan_template[:3, 2])
            elif stage == "features":
                cl: CenterlineResult = out["centerline"]
                res = cpd_features(cl.points, out["plane"], cfg.features)
            else:
                reg, cropped, cl = out["registration"], out["crop"], out["centerline"]
                plane: PlaneResult = out["plane"]
                feats: FeaturesResult = out["features"]
                T = reg.T_scan_template
                res = check_plausibility(
                    cropped.rod_points,
                    cl.points,
                    T,
                    bolt_top_height(T, plane),
                    float((feats.distances < 0).mean()) if len(feats.distances) else 0.0,
                    cropped.removed,
                    plausibility_limits(template),
                )
            timings[stage] = (time.perf_counter() - t0) * 1e3
            out[stage] = res
        d: Diagnostics = out[stage].diagnostics
        if d.status == "fail":
            return finish(stage, "; ".join(d.messages) or f"{stage} failed")
        if stop_after == stage:
            return finish()
    timings["total"] = sum(v for k, v in timings.items() if k != "total")
    return finish()
