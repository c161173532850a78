"""A fastener template from one reference scan: its pose found, its parts and its clip centerline
taken from the scan (no file I/O).

The reference scan is a fastener of the new type at 0 degrees (fully loose), seen by the
inspection camera. :func:`template_from_scan` needs either

* a **reference template** of the type (built from CAD: ``cad.template_from_meshes``, or an
  existing one): the scan is registered against it from its nominal pose (or ``T_guess``), the
  coarse search covering +-20 mm and +-15 degrees, and its regions are used; or
* **regions** (a boxes spec, ``commands/template.py``) and an **approximate pose**: the pose is
  refined from the scan itself -- the bolt axis (the head's flat top) and the base plate's plane
  by registering the scan against a first template cut from it at the approximate pose, the yaw
  from the long straight step edges that run along the rail (the rail foot's edge, the
  insulation block's sides: :func:`rail_yaw_deg`).

The parts are the scan's points (flying pixels removed) inside the regions named like them, at
the found pose, thinned as the shipped template's. The nominal clip centerline is the pipeline's
measured centerline of the reference scan, ordered into one polyline (``tube.order_polyline``:
the pieces hidden under the washer are joined by tangent), so every method (``profile``,
``cpd-plus``) works on a scan-built template.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy import ndimage

from cpd_viewer.core.regions import Box, Region
from cpd_viewer.types import (
    Points,
    Transform,
    invert_transform,
    rotation_about,
    transform_points,
)

from .tube import distance_to_polyline, order_polyline
from .visibility import MAX_INCIDENCE_DEG

if TYPE_CHECKING:
    from cpd_viewer.template import Template

TEMPLATE_PARTS = ("bolt", "base_plate", "insulation_block")

CLIP_CLEARANCE_MM = 0.75
"""Scan points closer than a bar radius + this to the clip's centerline are the clip, not a part."""


def _registered(scan, template, cfg, T_guess: Transform | None) -> tuple[Transform, Any]:
    """The pipeline's registration of ``scan`` against ``template`` from ``T_guess`` (or its nominal)."""
    from cpd_viewer.pipeline import run_pipeline

    tpl = template if T_guess is None else replace(template, nominal_T_scan_template=np.asarray(T_guess, float))
    res = run_pipeline(scan, tpl, cfg, stop_after="registration")
    if res.registration is None or not res.registration.ok:
        why = res.error or "registration did not run"
        raise ValueError(f"the reference scan does not register against the template ({why})")
    return res.registration.T_scan_template, res


def parts_in_regions(
    points_scan: Points,
    T_scan_template: Transform,
    regions: dict[str, list[Region]],
    voxel_mm: dict[str, float],
    within: Box | None = None,
) -> dict[str, Points]:
    """Template-frame points of each part: the scan points inside the part's regions (and inside
    ``within``, the ROI), thinned."""
    from cpd_viewer.synth.template_parts import voxel_centroids

    p_t = transform_points(invert_transform(np.asarray(T_scan_template, float)), np.asarray(points_scan, float))
    if within is not None:
        p_t = p_t[within.contains(p_t)]
    out = {}
    for name, regs in regions.items():
        inside = np.zeros(len(p_t), bool)
        for r in regs:
            inside |= r.contains(p_t)
        out[name] = voxel_centroids(p_t[inside], float(voxel_mm.get(name, 0.5)))
    return out


def rail_yaw_deg(
    points_t: Points, roi: Box, *, search_deg: float = 20.0, cell_mm: float = 0.5, step_mm: float = 3.0
) -> tuple[float, dict[str, float]]:
    """The yaw (degrees, about template +z) of the long straight step edges in ``points_t``
    (template frame of a pose whose z axis and origin are right): the direction of the rail.

    The upper edges of height steps (cells of a ``cell_mm`` height map at least ``step_mm`` above
    a neighbour: the rail foot's edge, the insulation block's long sides, ...) are projected
    across candidate directions within +-``search_deg`` of +x; the direction in which they pile
    up most sharply (sum of squared histogram counts, 0.5 mm bins) is refined by a least-squares
    fit of one common direction to the edge lines found there.

    Returns:
        (yaw_deg, details): rotate the frame by ``yaw_deg`` about z to put +x along the edges.

    Raises:
        ValueError: Too few step edges.
    """
    p = points_t[roi.contains(points_t)]
    if len(p) < 1000:
        raise ValueError("too few points in the ROI to find the rail's direction")
    lo = p[:, :2].min(axis=0)
    ij = np.floor((p[:, :2] - lo) / cell_mm).astype(np.int64)
    shape = tuple(ij.max(axis=0) + 1)
    zmax = np.full(shape, -np.inf)
    np.maximum.at(zmax, (ij[:, 0], ij[:, 1]), p[:, 2])
    occ = np.isfinite(zmax)
    low = ndimage.minimum_filter(np.where(occ, zmax, np.inf), size=3, mode="constant", cval=np.inf)
    upper = occ & (zmax - low > step_mm)
    cells = np.argwhere(upper)
    if len(cells) < 100:
        raise ValueError("too few step edges in the ROI to find the rail's direction")
    # the scan points at those cells' tops: the edge's position at full resolution
    at_edge = upper[ij[:, 0], ij[:, 1]] & (p[:, 2] > zmax[ij[:, 0], ij[:, 1]] - 1.0)
    e = p[at_edge, :2]
    best, best_score = 0.0, -1.0
    for psi in np.arange(-search_deg, search_deg + 1e-9, 0.1):
        c, s = math.cos(math.radians(psi)), math.sin(math.radians(psi))
        y = -s * e[:, 0] + c * e[:, 1]
        h = np.bincount(np.floor((y - y.min()) / 0.5).astype(np.int64))
        score = float((h.astype(np.float64) ** 2).sum())
        if score > best_score:
            best, best_score = float(psi), score
    # refine: the edge lines of the best direction (histogram peaks), one common direction
    c, s = math.cos(math.radians(best)), math.sin(math.radians(best))
    y = -s * e[:, 0] + c * e[:, 1]
    x = c * e[:, 0] + s * e[:, 1]
    h = np.bincount(np.floor((y - y.min()) / 0.5).astype(np.int64))
    peaks = [b for b in np.argsort(h)[::-1][:20] if h[b] >= max(50, 0.3 * h.max())]
    lines = []
    for b in peaks:
        y0 = y.min() + 0.5 * (b + 0.5)
        sel = np.abs(y - y0) < 1.0
        if sel.sum() >= 30 and np.ptp(x[sel]) > 40.0:
            lines.append(sel)
    if not lines:
        return best, {"yaw_grid_deg": best, "lines": 0}

    def height_at(xy: np.ndarray) -> np.ndarray:
        k = np.floor((xy - lo) / cell_mm).astype(np.int64)
        ok = np.all((k >= 0) & (k < np.array(shape)), axis=1)
        out = np.full(len(xy), np.nan)
        v = zmax[k[ok, 0], k[ok, 1]]
        out[ok] = np.where(np.isfinite(v), v, np.nan)
        return out

    # each line's edge: per 1 mm along it and per side it steps down to, the point farthest
    # towards the low side; then y = m x + b_g for each such group g, one slope m
    nrm = np.array([-s, c])
    groups = []
    for sel in lines:
        pe, xe, ye = e[sel], x[sel], y[sel]
        with np.errstate(invalid="ignore"):
            up = height_at(pe + 2.0 * nrm) - height_at(pe - 2.0 * nrm)
        for towards_low in (-1.0, 1.0):  # +n higher: the low side is at -n
            g = (up > 0) if towards_low < 0 else (up < 0)
            if g.sum() < 20:
                continue
            bins = np.floor(xe[g] - xe[g].min()).astype(np.int64)
            order = np.lexsort((-towards_low * ye[g], bins))
            first = np.r_[True, bins[order][1:] != bins[order][:-1]]
            idx = order[first]
            if len(idx) >= 15:
                groups.append((xe[g][idx], ye[g][idx]))
    if not groups:
        return best, {"yaw_grid_deg": best, "lines": len(lines)}
    rows, rhs = [], []
    for k, (xg, yg) in enumerate(groups):
        a = np.zeros((len(xg), 1 + len(groups)))
        a[:, 0] = xg
        a[:, 1 + k] = 1.0
        rows.append(a)
        rhs.append(yg)
    A, bvec = np.vstack(rows), np.concatenate(rhs)
    keep = np.ones(len(bvec), bool)
    for _ in range(3):  # trim points off the lines (corners, the clip crossing)
        sol = np.linalg.lstsq(A[keep], bvec[keep], rcond=None)[0]
        res = bvec - A @ sol
        sigma = 1.4826 * float(np.median(np.abs(res[keep]))) + 1e-3
        keep = np.abs(res) < 3.0 * sigma
    yaw = best + math.degrees(math.atan(sol[0]))
    return yaw, {
        "yaw_grid_deg": best,
        "lines": len(lines),
        "edge_groups": len(groups),
        "edge_points": int(keep.sum()),
        "line_rms_mm": float(np.sqrt(np.mean(res[keep] ** 2))),
    }


def clean_points(scan, roi: Box, T_scan_template: Transform, cfg) -> Points:
    """The scan's points in the ROI at ``T_scan_template``, flying pixels removed (the preprocess stage)."""
    from cpd_viewer.core.preprocess import preprocess

    return preprocess(
        scan.points,
        roi.min,
        roi.max,
        np.asarray(T_scan_template, float),
        cfg.preprocess,
        organized_shape=scan.organized_shape,
        pixel_index=scan.pixel_index,
    ).points


def _level(p_t: Points) -> Transform:
    """``T_old_new``: the frame whose z = 0 is the plane fitted to ``p_t`` (plate-top points in the
    old frame, trimmed least squares), its origin below the old one."""
    q = p_t
    coef: np.ndarray = np.zeros(3)
    for _ in range(5):
        A = np.c_[q[:, 0], q[:, 1], np.ones(len(q))]
        coef = np.linalg.lstsq(A, q[:, 2], rcond=None)[0]
        res = q[:, 2] - A @ coef
        sigma = 1.4826 * float(np.median(np.abs(res))) + 1e-3
        keep = np.abs(res) < 3.0 * sigma
        if keep.all() or keep.sum() < 100:
            break
        q = q[keep]
    a, b, d = coef
    n = np.array([-a, -b, 1.0]) / math.sqrt(a * a + b * b + 1.0)
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, n)
    ang = math.atan2(float(np.linalg.norm(v)), float(n @ z))
    T = np.eye(4)
    if np.linalg.norm(v) > 1e-12:
        T[:3, :3] = rotation_about(v, ang)
    T[:3, 3] = [0.0, 0.0, d]
    return T


def _head_centre(p_t: Points, bolt_regions: list[Region]) -> np.ndarray:
    """(x, y) of the bolt head's flat top in a levelled frame: the median of the highest
    plateau of the points in the bolt's regions (good to a few tenths of a mm: registration
    refines it)."""
    inside = np.zeros(len(p_t), bool)
    for r in bolt_regions:
        inside |= r.contains(p_t)
    q = p_t[inside]
    if len(q) < 100:
        raise ValueError("too few points in the bolt's region to find the bolt axis (pose too far off?)")
    top = float(np.percentile(q[:, 2], 99.5))
    plateau = q[np.abs(q[:, 2] - top) < 0.5]
    return np.median(plateau[:, :2], axis=0)


def _refine_pose(
    scan, spec_tpl_fn, roi: Box, T0: Transform, cfg, regions_by_part, vox
) -> tuple[Transform, dict[str, Any]]:
    """The pose from an approximate one and the scan alone: the base plate's plane (height and
    tilt), the rail's direction (yaw, ``rail_yaw_deg``), the bolt head's centre (axis), then the
    pipeline's registration against a template cut from the scan in that frame (the axis and
    the plane to its precision)."""
    T = np.asarray(T0, float)
    info: dict[str, Any] = {}
    pts = clean_points(scan, roi.grown(10.0), T, cfg)
    # 1. plate plane: the plate region's points near z = 0
    p_t = transform_points(invert_transform(T), pts)
    plate = np.zeros(len(p_t), bool)
    for r in regions_by_part["base_plate"]:
        plate |= r.contains(p_t)
    plate &= np.abs(p_t[:, 2]) < 8.0
    if plate.sum() < 200:
        raise ValueError("too few points in the base plate's region near the approximate pose")
    T = T @ _level(p_t[plate])
    # 2. yaw from the rail's edges
    p_t = transform_points(invert_transform(T), pts)
    yaw, yinfo = rail_yaw_deg(p_t, roi)
    Rz = np.eye(4)
    Rz[:3, :3] = rotation_about([0, 0, 1], math.radians(yaw))
    T = T @ Rz
    # 3. the bolt axis
    p_t = transform_points(invert_transform(T), pts)
    c = _head_centre(p_t, regions_by_part["bolt"])
    T = T @ np.array([[1, 0, 0, c[0]], [0, 1, 0, c[1]], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    d0 = invert_transform(np.asarray(T0, float)) @ T
    info["coarse"] = {
        "yaw_deg": round(yaw, 4),
        **{k: (round(v, 4) if isinstance(v, float) else v) for k, v in yinfo.items()},
        "moved_mm": round(float(np.linalg.norm(d0[:3, 3])), 4),
    }
    # 4. registration against a template cut from the scan in that frame
    parts = parts_in_regions(clean_points(scan, roi, T, cfg), T, regions_by_part, vox, roi)
    T1, res = _registered(scan, spec_tpl_fn(parts, T), cfg, T)
    d1 = invert_transform(T) @ T1
    info["registration"] = {
        "fitness": round(res.registration.fitness, 4),
        "rmse_mm": round(res.registration.rmse, 4),
        "moved_mm": round(float(np.linalg.norm(d1[:3, 3])), 4),
        "rotated_deg": round(float(np.degrees(np.arccos(np.clip((np.trace(d1[:3, :3]) - 1) / 2, -1, 1)))), 4),
    }
    return T1, info


def _scan_template(
    name: str,
    consts: dict[str, Any],
    T: Transform,
    parts: dict[str, Points],
    roi: Box,
    crop: tuple[Region, ...],
    top: Region,
    midpoint_gap: dict[str, Any],
    *,
    rod_radius_mm: float | None = None,
) -> Template:
    """A template of this route: ``parts`` (template frame) placed by ``T`` = ``T_scan_template``,
    the given regions, and the constants (``rod_radius_mm`` overrides the constants' radius)."""
    from cpd_viewer.template import Template

    radius = consts.get("rod_radius_mm", 6.5) if rod_radius_mm is None else rod_radius_mm
    return Template(
        name=name,
        rod_radius_mm=float(radius),
        thread_pitch_mm=float(consts.get("thread_pitch_mm", 3.0)),
        max_angle_deg=float(consts.get("max_angle_deg", 270.0)),
        nominal_T_scan_template=T,
        parts=parts,
        registration_parts=TEMPLATE_PARTS,
        roi=roi,
        crop_boxes=crop,
        bolt_top_box=top,
        midpoint_gap=midpoint_gap,
        axis_part="bolt",
        plane_part="base_plate",
    )


def template_from_scan(
    scan,
    *,
    name: str,
    cfg=None,
    reference=None,
    regions: dict[str, Any] | None = None,
    T_guess: Transform | None = None,
    centerline: Points | None = None,
    rod_radius_mm: float | None = None,
    voxel_mm: dict[str, float] | None = None,
    meta: dict[str, Any] | None = None,
):
    """A template of ``scan``'s fastener (see the module docstring).

    Args:
        scan: The reference scan (``Scan``, scan frame, mm), a fastener at 0 degrees.
        name: The template's name.
        cfg: Pipeline config (default ``PipelineConfig()``).
        reference: A template of the type (its parts for registration, its regions and constants).
        regions: Without ``reference``: ``{"roi": Box, "crop": [Region], "bolt_top": Region,
            "midpoint_gap": {...}, "part_regions": {part: [Region]}, "constants": {...},
            "nominal_T_scan_template": T}`` (``commands.template.regions_from_spec``).
        T_guess: Approximate pose (template -> scan); default the nominal one.
        centerline: The nominal clip centerline (template frame) instead of the measured one.
        rod_radius_mm: The bar radius (default the reference's or the constants').

    Returns:
        (template, info): info holds the pose found, its registration and the centerline fit.

    Raises:
        ValueError: No reference and no regions, a failed registration, too few part points, or
            a centerline that cannot be measured (the message says which).
    """
    from cpd_viewer.config import PipelineConfig
    from cpd_viewer.core.normals import estimate_normals
    from cpd_viewer.pipeline import run_pipeline
    from cpd_viewer.synth.template_parts import DEFAULT_VOXEL_MM

    cfg = cfg or PipelineConfig()
    vox = {**DEFAULT_VOXEL_MM, **(voxel_mm or {})}
    info: dict[str, Any] = {}
    if reference is not None:
        roi, crop, top = reference.roi, tuple(reference.crop_boxes), reference.bolt_top_box
        mg = dict(reference.midpoint_gap)
        consts = {
            "rod_radius_mm": reference.rod_radius_mm,
            "thread_pitch_mm": reference.thread_pitch_mm,
            "max_angle_deg": reference.max_angle_deg,
        }
        T_nom = reference.nominal_T_scan_template
        by_part = {n: [r for r in crop if r.name == n] for n in TEMPLATE_PARTS}
        T, res = _registered(scan, reference, cfg, T_guess)
        reg = res.registration
        info["registration"] = {
            "against": reference.name,
            "fitness": round(reg.fitness, 4),
            "rmse_mm": round(reg.rmse, 4),
            "yaw_deg": round(reg.yaw_deg, 4),
            "tilt_deg": round(reg.tilt_deg, 4),
        }
    elif regions is not None:
        roi, crop, top = regions["roi"], tuple(regions["crop"]), regions["bolt_top"]
        mg = dict(regions.get("midpoint_gap", {}))
        consts = dict(regions.get("constants", {}))
        T_nom = np.asarray(regions["nominal_T_scan_template"], float)
        by_part = regions.get("part_regions") or {n: [r for r in crop if r.name == n] for n in TEMPLATE_PARTS}

        def tpl_at(parts: dict[str, Points], T: Transform) -> Template:  # the bootstrap template
            _check_parts(parts)
            return _scan_template(name, consts, T, parts, roi, crop, top, mg)

        T, info["pose_refinement"] = _refine_pose(
            scan, tpl_at, roi, T_nom if T_guess is None else T_guess, cfg, by_part, vox
        )
    else:
        raise ValueError("a template from a scan needs a reference template (CAD or existing) or regions")
    missing = [n for n in TEMPLATE_PARTS if not by_part.get(n)]
    if missing:
        raise ValueError(f"no region named {', '.join(missing)} to cut that part out of the scan")
    clean = clean_points(scan, roi, T, cfg)
    parts = parts_in_regions(clean, T, by_part, vox, roi)
    _check_parts(parts)
    radius = float(rod_radius_mm if rod_radius_mm is not None else consts.get("rod_radius_mm", 6.5))
    base = _scan_template(name, consts, T, parts, roi, crop, top, mg, rod_radius_mm=radius)
    if centerline is None:
        res = run_pipeline(scan, base, cfg, stop_after="centerline")
        if res.centerline is None or res.registration is None:
            raise ValueError(f"the reference scan's clip centerline cannot be measured ({res.error})")
        c_t = transform_points(invert_transform(res.registration.T_scan_template), res.centerline.points)
        centerline, pieces = order_polyline(c_t, voxel_mm=1.0, link_mm=3.5, spacing_mm=1.0)
        if centerline[0, 0] > centerline[-1, 0]:
            centerline = centerline[::-1].copy()
        info["centerline"] = {
            "from": "measured on the reference scan",
            "pieces": pieces,
            "points": len(res.centerline.points),
            "length_mm": round(float(np.linalg.norm(np.diff(centerline, axis=0), axis=1).sum()), 2),
        }
    # the parts without the clip: no point within a bar radius (+ CLIP_CLEARANCE_MM) of its centerline
    c_scan = transform_points(np.asarray(T, float), np.asarray(centerline, float))
    near_clip = distance_to_polyline(clean, c_scan) < radius + CLIP_CLEARANCE_MM
    # ... and, as a CAD template's, only surfaces seen below MAX_INCIDENCE_DEG (steep walls drop
    # out of scans at other poses)
    cand = clean[~near_clip]
    nres = estimate_normals(cand, replace(cfg.normals, k=16, orientation="camera"))
    cos_cam = np.abs(np.einsum("ij,ij->i", nres.normals, -cand)) / np.linalg.norm(cand, axis=1)
    flat = cos_cam >= math.cos(math.radians(MAX_INCIDENCE_DEG))
    parts = parts_in_regions(cand[flat], T, by_part, vox, roi)
    _check_parts(parts)
    info["clip_points_excluded"] = int(near_clip.sum())
    info["steep_points_excluded"] = int((~flat).sum())
    parts["rod_centerline"] = np.asarray(centerline, float)
    info["T_scan_template"] = np.round(T, 9).tolist()
    tpl = replace(
        base,
        parts=parts,
        nominal_T_scan_template=np.asarray(T_nom, float),
        meta={**(meta or {}), "reference_scan": info},
    )
    return tpl, info


def _check_parts(parts: dict[str, Points]) -> None:
    few = [f"{n} ({len(p)})" for n, p in parts.items() if len(p) < 50]
    if few:
        raise ValueError(
            f"parts {', '.join(few)} have fewer than 50 points in the reference scan (regions or pose wrong?)"
        )


__all__ = ["parts_in_regions", "rail_yaw_deg", "template_from_scan"]
