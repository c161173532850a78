"""A fastener template from CAD part meshes (no file I/O: ``mesh_io`` reads the files).

:func:`template_from_meshes` takes the parts' meshes in the template frame (``meshes``: frames,
units, origin) and derives everything a template holds:

* **part points** (bolt with its washer or flange, base plate, insulation block): the surface
  samples the nominal camera *and* projector see past every other part (``visibility``),
  thinned to the shipped template's spacing (0.5 mm; the plate 1.5 mm);
* **the nominal clip centerline and bar radius**: a tube fit to the clip mesh (``tube``) or a
  given polyline;
* **the ROI**: the clip, bolt and block with ``Margins.roi_mm`` around them, reaching out to
  the base plate's edges nearby (registration reads the yaw from the plate's outline);
* **the removal regions**, each in the shape of its part (``core.regions``), grown by the
  tolerances in :class:`Margins`: the bolt + washer as a cylinder about the bolt axis (from
  below the lowest washer bottom at full travel up through the ROI), the base plate top as a
  box up to the rail foot's edge, the insulation block as an oriented box, the rail foot as one
  half-space under its top plane (a 1:4 slope is one plane, not stair steps); the bolt-top
  plane's region as a cylinder inside the head's flat top (a hex head's chamfer excluded); the
  midpoint-gap method's block-top box.

The tolerance defaults are those the synthetic WJ-8 template was derived with
(``synth.template_spec``): registration error 1 mm, parts placed within +-1 mm / +-1 degree.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import trimesh

from cpd_viewer.core.regions import Box, Cylinder, HalfSpace, OrientedBox, Region
from cpd_viewer.types import Points, Transform

from .meshes import flat_top, surface_samples, up_faces
from .tube import TubeFit, fit_tube
from .visibility import MAX_INCIDENCE_DEG, VisibleSurface, visible_surfaces

TEMPLATE_PARTS = ("bolt", "base_plate", "insulation_block")
"""Parts whose visible points a template holds (the washer belongs to the bolt)."""

CAD_PARTS = ("bolt", "washer", "base_plate", "insulation_block", "rail", "clip", "other")
"""Part names ``--cad`` takes: the template parts, a separate washer (moves with the bolt),
the rail and the clip (occluders; the rail foot gets a region, the clip gives the centerline)
and ``other`` (occluders only)."""

DEFAULT_VOXEL_MM: dict[str, float] = {"bolt": 0.5, "base_plate": 1.5, "insulation_block": 0.5}
"""Point spacing of each part (mm), as the shipped WJ-8 template."""


@dataclass(frozen=True)
class Margins:
    """Tolerances the regions are grown by (mm, degrees): how far a scanned fastener of this
    type may differ from its CAD, and how far registration may be off."""

    registration_error_mm: float = 1.0
    """The registered frame may be off by about this."""
    placement_tol_mm: float = 1.0
    """Block and rail placed within +- this of their CAD position."""
    placement_tol_deg: float = 1.0
    """... and within +- this of their CAD yaw."""
    height_tol_mm: float = 1.5
    """Bolt head and washer sit up to this above / below their CAD height at 0 degrees (clip
    free height, head height, preload)."""
    block_height_tol_mm: float = 0.2
    """Insulation block height tolerance."""
    washer_clearance_mm: float | None = None
    """How far a separate washer may sit off the bolt axis (None: 0.6 with a washer part, 0 for
    a flange)."""
    roi_mm: float = 20.0
    """The ROI reaches this far beyond the clip, bolt and block."""
    roi_growth_mm: float = 25.0
    """``PreprocessConfig.roi_margin_mm``: regions that reach the ROI's border extend this far beyond."""

    def __post_init__(self) -> None:
        for k, v in asdict(self).items():
            if v is not None and not (math.isfinite(v) and v >= 0):
                raise ValueError(f"margin {k} must be a finite number >= 0, got {v}")

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """Names of the margins (``--margin NAME=VALUE``)."""
        return tuple(cls.__dataclass_fields__)


@dataclass(frozen=True)
class CadTemplateInputs:
    """What :func:`template_from_meshes` needs besides the meshes."""

    name: str
    thread_pitch_mm: float = 3.0
    max_angle_deg: float = 270.0
    rod_radius_mm: float | None = None
    """The clip's bar radius (None: fitted to the clip mesh)."""
    centerline: Points | None = None
    """The nominal clip centerline (template frame; None: fitted to the clip mesh)."""
    nominal_T_scan_template: Transform | None = None
    """The scanner's nominal pose (None: 600 mm above the plate, looking down)."""
    scanner: Any = None
    """The camera and projector (a ``synth.ScannerConfig``; None: the default one)."""
    margins: Margins = field(default_factory=Margins)
    voxel_mm: dict[str, float] = field(default_factory=dict)
    render_scale: float = 1.0
    """Pixel grid the parts are ray cast on, relative to the camera's (1: 0.24 mm pixels at 600 mm)."""
    meta: dict[str, Any] = field(default_factory=dict)


def _radial(v: Points) -> np.ndarray:
    return np.hypot(v[:, 0], v[:, 1])


def _vertices(meshes: list[trimesh.Trimesh]) -> Points:
    return np.concatenate([np.asarray(m.vertices, float) for m in meshes]) if meshes else np.zeros((0, 3))


def roi_box(parts: dict[str, list[trimesh.Trimesh]], centerline: Points, rod_radius: float, margins: Margins) -> Box:
    """The ROI: clip, bolt and block with ``roi_mm`` around them, out to plate edges nearby."""
    pts = [centerline - [0, 0, rod_radius], centerline + [0, 0, rod_radius]]
    for n in ("bolt", "washer", "insulation_block"):
        if parts.get(n):
            v = _vertices(parts[n])
            pts.append(v[v[:, 2] > -1.0])
    allp = np.concatenate(pts)
    lo = allp.min(axis=0) - margins.roi_mm
    hi = allp.max(axis=0) + margins.roi_mm
    lo[:2] -= rod_radius
    hi[:2] += rod_radius
    plate = _vertices(parts.get("base_plate", []))
    if len(plate):
        plo, phi = plate.min(axis=0), plate.max(axis=0)
        for d in (0, 1):  # a plate edge within 30 mm of the ROI's side: take it in (+10 mm)
            if abs(plo[d] - lo[d]) < 30.0:
                lo[d] = min(lo[d], plo[d] - 10.0)
            if abs(phi[d] - hi[d]) < 30.0:
                hi[d] = max(hi[d], phi[d] + 10.0)
    lo[2] = -5.0
    top = max(float(allp[:, 2].max()), 0.0)
    hi[2] = top + 15.0
    return Box("roi", np.round(lo, 3), np.round(hi, 3))


def _flat_top_inscribed_radius(bolt: list[trimesh.Trimesh]) -> float:
    """Radius of the largest disk about the axis inside the head's flat top (a hex head's
    chamfer and corners excluded): min over 10 degree sectors of the top's outermost samples."""
    z_top, _, _ = flat_top(bolt)
    pts = []
    for m in bolt:
        f = up_faces(m)
        if not len(f):
            continue
        sub = m.submesh([f], append=True)
        assert isinstance(sub, trimesh.Trimesh)
        p, _, _ = surface_samples(sub, 0.2)
        pts.append(p[p[:, 2] > z_top - 0.3])
    p = np.concatenate(pts)
    ang = np.arctan2(p[:, 1], p[:, 0])
    b = ((ang + np.pi) / (2 * np.pi) * 36).astype(int) % 36
    r = _radial(p)
    outer = [r[b == i].max() for i in range(36) if (b == i).any()]
    if len(outer) < 36:
        raise ValueError("the bolt head's flat top is not a disk about the bolt axis (is the origin on the axis?)")
    return float(min(outer))


def _block_region(block: list[trimesh.Trimesh], m: Margins) -> tuple[Region, dict[str, Any], float]:
    """(the block's removal region, the midpoint gap's block-top box, the block's top height)."""
    v = _vertices(block)
    xy = v[:, :2]
    c = xy.mean(axis=0)
    w, vec = np.linalg.eigh(np.cov((xy - c).T))
    major = vec[:, int(np.argmax(w))]
    yaw = math.degrees(math.atan2(major[1], major[0]))
    yaw = (yaw + 90.0) % 180.0 - 90.0  # the long side's direction, in (-90, 90]
    if abs(yaw) > 45.0:
        yaw -= math.copysign(90.0, yaw)
    rail_yaw_mm = 110.0 * math.sin(math.radians(0.5 * m.placement_tol_deg))
    dx = m.placement_tol_mm + 0.3 + m.registration_error_mm
    dy = m.placement_tol_mm + 0.6 * rail_yaw_mm + m.registration_error_mm
    top = float(v[:, 2].max())
    z1 = top + m.block_height_tol_mm + m.registration_error_mm + 0.3
    R = np.array(
        [
            [math.cos(math.radians(yaw)), -math.sin(math.radians(yaw)), 0.0],
            [math.sin(math.radians(yaw)), math.cos(math.radians(yaw)), 0.0],
            [0.0, 0.0, 1.0],
        ]
    )
    local = (v - np.r_[c, 0.0]) @ R
    llo, lhi = local.min(axis=0), local.max(axis=0)
    inset = m.placement_tol_mm + 0.6
    if abs(yaw) < 0.05:
        lo, hi = v.min(axis=0), v.max(axis=0)
        region: Region = Box(
            "insulation_block", np.array([lo[0] - dx, lo[1] - dy, -40.0]), np.array([hi[0] + dx, hi[1] + dy, z1])
        )
        tb = {"min": [lo[0] + inset, lo[1] + inset, top - 1.5], "max": [hi[0] - inset, hi[1] - inset, top + 1.5]}
    else:
        lo_l = np.array([llo[0] - dx, llo[1] - dy, -40.0])
        hi_l = np.array([lhi[0] + dx, lhi[1] + dy, z1])
        centre_l = 0.5 * (lo_l + hi_l)
        centre = np.r_[c, 0.0] + R @ centre_l
        region = OrientedBox("insulation_block", centre, 0.5 * (hi_l - lo_l), R)
        # the axis-aligned box inside the inset top
        corners = np.array([[x, y] for x in (llo[0] + inset, lhi[0] - inset) for y in (llo[1] + inset, lhi[1] - inset)])
        world = corners @ R[:2, :2].T + c
        xs, ys = np.sort(world[:, 0]), np.sort(world[:, 1])
        tb = {"min": [xs[1], ys[1], top - 1.5], "max": [xs[2], ys[2], top + 1.5]}
    tb = {k: [round(float(x), 3) for x in val] for k, val in tb.items()}
    return region, tb, top


def _rail_foot_region(rail: VisibleSurface, roi: Box, m: Margins) -> tuple[HalfSpace | None, dict[str, Any]]:
    """A half-space under the rail foot's top plane: the lowest up-facing plane of the rail's
    visible surface inside the ROI, fitted to its points, shifted by the placement tolerance
    and raised by the registration error."""
    p, n = rail.points, rail.normals
    inside = np.all((p[:, :2] >= roi.min[:2]) & (p[:, :2] <= roi.max[:2]), axis=1) & (n[:, 2] > 0.5)
    p, n = p[inside], n[inside]
    if len(p) < 30:
        return None, {"rail_foot": "no up-facing rail surface visible inside the ROI"}
    # group the points by plane (normal to 0.02, offset to 0.5 mm), take the lowest large one
    key = np.c_[np.round(n / 0.02), np.round(np.einsum("ij,ij->i", p, n) / 0.5)].astype(np.int64)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    groups = [g for g in range(len(cnt)) if cnt[g] >= max(30, 0.05 * len(p))]
    if not groups:
        return None, {"rail_foot": "no planar up-facing rail surface inside the ROI"}
    g = min(groups, key=lambda g: float(np.median(p[inv == g, 2])))
    q = p[inv == g]
    A = np.c_[q[:, 0], q[:, 1], np.ones(len(q))]
    a, b, d = np.linalg.lstsq(A, q[:, 2], rcond=None)[0]  # z = a x + b y + d
    normal = np.array([-a, -b, 1.0])
    scale = float(np.linalg.norm(normal))
    normal /= scale
    offset = d / scale
    rail_yaw_mm = 110.0 * math.sin(math.radians(0.5 * m.placement_tol_deg))
    shift = m.placement_tol_mm + rail_yaw_mm
    above = m.registration_error_mm + 0.5
    offset += shift * float(np.hypot(normal[0], normal[1])) + above * normal[2]
    grow = m.roi_growth_mm + 5.0
    edge_y = float(q[:, 1].min())
    within = Box(
        "rail_foot.within",
        np.array([roi.min[0] - grow, edge_y - shift - m.registration_error_mm, -40.0]),
        np.array([roi.max[0] + grow, roi.max[1] + 2.0, 40.0 + float(q[:, 2].max())]),
    )
    return HalfSpace("rail_foot", normal, offset, within), {
        "rail_foot_slope": float(np.hypot(a, b)),
        "rail_foot_edge_y": edge_y,
    }


def fit_regions(
    parts: dict[str, list[trimesh.Trimesh]],
    roi: Box,
    *,
    travel_mm: float,
    margins: Margins,
    rail: VisibleSurface | None = None,
) -> dict[str, Any]:
    """The removal regions, the bolt-top region and the block-top box of CAD parts (template frame).

    Returns:
        ``{"crop": [Region, ...], "bolt_top": Region, "block_top_box": {"min", "max"},
        "fit": {...numbers for the meta}}``.
    """
    m = margins
    e = m.registration_error_mm
    fit: dict[str, Any] = {}
    grow = m.roi_growth_mm + 5.0
    top_z = float(roi.max[2]) + m.roi_growth_mm
    bolt_meshes = parts["bolt"] + parts.get("washer", [])
    bv = _vertices(bolt_meshes)
    above = bv[bv[:, 2] > 0.0]
    r_max = float(_radial(above).max())
    wide = above[_radial(above) > 0.5 * r_max]
    washer_bottom = float(wide[:, 2].min())
    clearance = m.washer_clearance_mm if m.washer_clearance_mm is not None else (0.6 if parts.get("washer") else 0.0)
    r_bolt = r_max + clearance + e + 0.4
    bolt = Cylinder("bolt", np.zeros(2), r_bolt, washer_bottom - travel_mm - m.height_tol_mm - e - 0.3, top_z)
    fit.update(bolt_radius_mm=r_max, washer_bottom_z=washer_bottom)
    crop: list[Region] = [bolt]
    # base plate top, up to the rail foot's edge
    plate_v = _vertices(parts["base_plate"])
    plate_top = float(plate_v[:, 2].max()) if len(plate_v) else 0.0
    foot = None
    if rail is not None:
        foot, info = _rail_foot_region(rail, roi, m)
        fit.update(info)
    y_hi = fit["rail_foot_edge_y"] + 1.0 if foot is not None else float(roi.max[1]) + grow
    crop.append(
        Box(
            "base_plate",
            np.array([roi.min[0] - grow, roi.min[1] - grow, -40.0]),
            np.array([roi.max[0] + grow, y_hi, min(plate_top, 0.0) + 2.5]),
        )
    )
    block, block_top_box, block_top = _block_region(parts["insulation_block"], m)
    crop.append(block)
    if foot is not None:
        crop.append(foot)
    # the bolt-top plane: inside the head's flat top, any height it takes
    z_top, _, _ = flat_top(parts["bolt"])
    r_flat = _flat_top_inscribed_radius(parts["bolt"])
    bolt_top = Cylinder(
        "bolt_top", np.zeros(2), 0.7 * r_flat, z_top - travel_mm - m.height_tol_mm - 3.0, z_top + m.height_tol_mm + 5.0
    )
    fit.update(bolt_top_z=z_top, flat_top_radius_mm=r_flat, block_top_z=block_top)
    return {"crop": crop, "bolt_top": bolt_top, "block_top_box": block_top_box, "fit": fit}


def clip_tube(clip: list[trimesh.Trimesh], radius_mm: float | None = None) -> TubeFit:
    """The clip's bar radius and nominal centerline from its meshes (surface samples, smooth normals).

    The centerline starts at its end of lower x (the synthetic WJ-8's order)."""
    pts, nrm = [], []
    for mesh in clip:
        p, n, _ = surface_samples(mesh, 0.6, smooth_normals=True)
        pts.append(p)
        nrm.append(n)
    fit = fit_tube(np.concatenate(pts), np.concatenate(nrm), radius_mm=radius_mm)
    if fit.centerline[0, 0] > fit.centerline[-1, 0]:
        fit = TubeFit(fit.radius_mm, fit.centerline[::-1].copy(), fit.line_fraction, fit.spread_mm, fit.pieces)
    return fit


def visible_parts(
    parts: dict[str, list[trimesh.Trimesh]],
    scanner: Any,
    T_scan_template: Transform,
    roi: Box,
    voxel_mm: dict[str, float] | None = None,
    *,
    scale: float = 1.0,
) -> tuple[dict[str, Points], VisibleSurface | None, dict[str, Any]]:
    """The template parts' visible points inside the ROI (thinned), the rail's visible surface
    (None without a rail), and the counts for the meta."""
    from cpd_viewer.synth.template_parts import voxel_centroids

    vox = {**DEFAULT_VOXEL_MM, **(voxel_mm or {})}
    vis, stats = visible_surfaces(parts, scanner, T_scan_template, scale=scale)
    out: dict[str, Points] = {}
    counts: dict[str, Any] = {"pixels": stats}
    for name in TEMPLATE_PARTS:
        p = np.concatenate([vis[n].points for n in ((name, "washer") if name == "bolt" else (name,)) if n in vis])
        inside = roi.contains(p)
        out[name] = voxel_centroids(p[inside], vox[name])
        counts[name] = {"visible": len(p), "in_roi": int(inside.sum()), "points": len(out[name])}
    return out, vis.get("rail"), counts


def template_from_meshes(parts: dict[str, list[trimesh.Trimesh]], inputs: CadTemplateInputs):
    """A :class:`~cpd_viewer.template.Template` from part meshes in the template frame (mm).

    Args:
        parts: ``CAD_PARTS`` name -> meshes; bolt, base_plate and insulation_block are required,
            and a clip unless ``inputs.centerline`` is given.
        inputs: Name, constants, scanner, margins.

    Raises:
        ValueError: A required part is missing, or a part does not have the shape its region
            needs (the message names the part).
    """
    from cpd_viewer.synth.config import ScannerConfig
    from cpd_viewer.synth.scanner import nominal_T_scan_template
    from cpd_viewer.template import Template

    missing = [n for n in TEMPLATE_PARTS if not parts.get(n)]
    if missing:
        raise ValueError(f"missing CAD part(s) {', '.join(missing)} (--cad NAME=FILE)")
    unknown = sorted(set(parts) - set(CAD_PARTS))
    if unknown:
        raise ValueError(f"unknown CAD part(s) {', '.join(unknown)} (known: {', '.join(CAD_PARTS)})")
    scanner = inputs.scanner or ScannerConfig()
    T_nom = (
        np.asarray(inputs.nominal_T_scan_template, float)
        if inputs.nominal_T_scan_template is not None
        else nominal_T_scan_template(scanner.standoff_mm)
    )
    meta: dict[str, Any] = dict(inputs.meta)
    if inputs.centerline is not None:
        centerline = np.asarray(inputs.centerline, float)
        if inputs.rod_radius_mm is None:
            if not parts.get("clip"):
                raise ValueError("give the clip's bar radius (--rod-radius-mm) with a centerline file and no clip mesh")
            radius = clip_tube(parts["clip"]).radius_mm
        else:
            radius = float(inputs.rod_radius_mm)
        meta["centerline"] = "given polyline"
    else:
        if not parts.get("clip"):
            raise ValueError(
                "the nominal clip centerline needs a clip mesh (--cad clip=FILE) or a polyline (--centerline)"
            )
        tube = clip_tube(parts["clip"], inputs.rod_radius_mm)
        centerline, radius = tube.centerline, tube.radius_mm
        meta["centerline"] = {
            "from": "tube fit to the clip mesh",
            "radius_mm": round(tube.radius_mm, 4),
            "line_fraction": round(tube.line_fraction, 4),
            "spread_mm": round(tube.spread_mm, 4),
            "pieces": tube.pieces,
            "length_mm": round(float(np.linalg.norm(np.diff(centerline, axis=0), axis=1).sum()), 2),
        }
    travel = inputs.thread_pitch_mm * inputs.max_angle_deg / 360.0
    roi = roi_box(parts, centerline, radius, inputs.margins)
    pts, rail, counts = visible_parts(parts, scanner, T_nom, roi, inputs.voxel_mm, scale=inputs.render_scale)
    regions = fit_regions(parts, roi, travel_mm=travel, margins=inputs.margins, rail=rail)
    for n, p in pts.items():
        if len(p) < 50:
            raise ValueError(
                f"CAD part {n}: only {len(p)} points are visible from the nominal camera "
                "(frame or units wrong? the camera looks down the template's -z)"
            )
    pts["rod_centerline"] = centerline
    meta.update(
        visibility={
            "max_incidence_deg": MAX_INCIDENCE_DEG,
            "projector_baseline_mm": scanner.projector_baseline_mm,
            "standoff_mm": scanner.standoff_mm,
            "parts": counts,
        },
        regions_fit={k: (round(v, 4) if isinstance(v, float) else v) for k, v in regions["fit"].items()},
        margins=asdict(inputs.margins),
    )
    return Template(
        name=inputs.name,
        rod_radius_mm=float(round(radius, 4)),
        thread_pitch_mm=float(inputs.thread_pitch_mm),
        max_angle_deg=float(inputs.max_angle_deg),
        nominal_T_scan_template=T_nom,
        parts=pts,
        registration_parts=TEMPLATE_PARTS,
        roi=roi,
        crop_boxes=tuple(regions["crop"]),
        bolt_top_box=regions["bolt_top"],
        midpoint_gap={"slab_half_width_mm": 3.0, "block_top_box": regions["block_top_box"]},
        meta=meta,
        axis_part="bolt",
        plane_part="base_plate",
    )


__all__ = [
    "CAD_PARTS",
    "DEFAULT_VOXEL_MM",
    "TEMPLATE_PARTS",
    "CadTemplateInputs",
    "Margins",
    "clip_tube",
    "fit_regions",
    "roi_box",
    "template_from_meshes",
    "visible_parts",
]
