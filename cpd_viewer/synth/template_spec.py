"""A fastener template for any synthetic fastener family, its regions derived from the geometry.

:func:`synth_template` renders the nominal fastener of a :class:`FastenerConfig` (round or hex
head, separate washer or flange, clip layout) as the camera sees it and derives the removal
regions from the family's dimensions and the config's tolerances, with explicit margins:

* bolt: a cylinder about the bolt axis covering the head and the washer/flange (their radius +
  the washer's clearance offset + the registration error), from below the lowest washer bottom
  any fastener reaches at the full angle up through the ROI;
* base plate: a box over the plate top up to the rail foot edge;
* insulation block: a box, grown by its placement tolerance;
* rail foot: a half-space under the foot's 1:4 top plane (shifted by the rail's placement
  tolerance, raised by the registration error), limited to the foot's side of the ROI;
* bolt top (the plane stage): a cylinder inside the head's flat top (round: the head's radius;
  hex with a chamfer: the flat disk inside the chamfer), covering the heights every fastener's
  top can take at every angle.

The height spreads (washer bottom and bolt top at 0 degrees over the fasteners of the config)
are measured by drawing fasteners from the config: they follow its tolerances, whatever they are.
"""

from __future__ import annotations

import math
from dataclasses import asdict
from typing import Any, TypedDict

import numpy as np

from cpd_viewer.core.regions import Box, Cylinder, HalfSpace, Region
from cpd_viewer.synth import geometry as g
from cpd_viewer.synth.config import FastenerConfig, ScannerConfig

ROI_MIN = (-110.0, -100.0, -5.0)
ROI_MAX = (110.0, 85.0, 70.0)
"""The region of interest around the fastener (template frame, mm): both clip layouts fit."""

REGISTRATION_ERROR_MM = 1.0
"""Registration error the regions tolerate (the registered frame may be off by about this)."""

ROI_GROWTH_MM = 25.0
"""``PreprocessConfig.roi_margin_mm``: regions reaching the ROI's border extend beyond it by this."""


def height_spread(cfg: FastenerConfig, n: int = 200, seed: int = 12345) -> dict[str, float]:
    """How far the washer bottom and the bolt top of fasteners drawn from ``cfg`` sit below /
    above the nominal fastener's at 0 degrees (mm): ``washer_low``, ``top_low``, ``top_high``
    (each >= 0), from ``n`` fasteners (deterministic)."""
    from cpd_viewer.synth.scanner import make_fastener

    nom = make_fastener(None, cfg)
    rng = np.random.default_rng(seed)
    w, t = [], []
    for i in range(n):
        try:
            f = make_fastener(rng, cfg, fastener_id=i)
        except ValueError:  # an impossible assembly: the dataset redraws it too
            continue
        w.append(f.washer_bottom_z0 - nom.washer_bottom_z0 - f.variation.preload_mm)
        t.append(f.bolt_top_z0 - nom.bolt_top_z0 - f.variation.preload_mm)
    if not w:
        raise ValueError("no fastener of this config assembles (tolerances too wide)")
    w_arr, t_arr = np.array(w), np.array(t)

    # 25 % + 0.2 mm beyond what the sample saw: the sample's extremes are not the population's.
    def grow(v: float) -> float:
        return float(max(0.0, v) * 1.25 + 0.2)

    return {"washer_low": grow(-w_arr.min()), "top_low": grow(-t_arr.min()), "top_high": grow(t_arr.max())}


def flat_top_radius(cfg: FastenerConfig) -> float:
    """Radius of the head's flat top (mm): the round head's radius, or the hex head's disk inside
    its chamfer (0.95 x half the width across flats; the whole hexagon without a chamfer: its
    inscribed circle)."""
    if cfg.head_shape == "hex" and cfg.head_chamfer_deg > 0:
        return 0.95 * cfg.head_radius_mm
    return cfg.head_radius_mm


def head_outer_radius(cfg: FastenerConfig) -> float:
    """Largest radius of the head (a hex head's corners)."""
    return cfg.head_radius_mm / math.cos(math.pi / 6) if cfg.head_shape == "hex" else cfg.head_radius_mm


def synth_regions(cfg: FastenerConfig) -> dict[str, Any]:
    """The removal regions, the bolt-top region and the midpoint-gap block box of ``cfg``'s family.

    Returns:
        ``{"crop": [Region, ...], "bolt_top": Region, "block_top_box": {"min", "max"},
        "spread": height_spread(cfg)}`` (template frame, mm).
    """
    from cpd_viewer.synth.scanner import make_fastener

    nom = make_fastener(None, cfg)
    spread = height_spread(cfg)
    e = REGISTRATION_ERROR_MM
    travel = cfg.max_travel_mm + cfg.preload_range_mm[1]
    lo_x, hi_x = ROI_MIN[0] - ROI_GROWTH_MM - 5.0, ROI_MAX[0] + ROI_GROWTH_MM + 5.0
    lo_y = ROI_MIN[1] - ROI_GROWTH_MM - 5.0
    top_z = ROI_MAX[2] + ROI_GROWTH_MM
    # bolt: head + washer/flange, every fastener, every angle
    washer_offset = 0.0 if cfg.washer == "flange" else cfg.washer_offset_tol_mm * math.sqrt(2.0)
    r_bolt = max(cfg.washer_outer_radius_mm + washer_offset, head_outer_radius(cfg)) + e + 0.4
    washer_lowest = nom.washer_bottom_z0 - travel - spread["washer_low"]
    bolt = Cylinder("bolt", np.zeros(2), r_bolt, washer_lowest - e - 0.3, top_z)
    # base plate top up to the rail foot edge
    plate = Box("base_plate", np.array([lo_x, lo_y, -40.0]), np.array([hi_x, g.RAIL_FOOT_EDGE_Y + 1.0, 2.5]))
    # insulation block, grown by its placement (shift, yaw at its ends) and the registration error
    tol = cfg.placement_tol_mm
    rail_yaw_mm = 110.0 * math.sin(math.radians(0.5 * cfg.placement_tol_deg))
    block_dx = tol + 0.3 + e
    block_dy = tol + 0.6 * rail_yaw_mm + e
    block_top = g.BLOCK_MAX[2] + cfg.block_height_tol_mm
    block = Box(
        "insulation_block",
        np.array([g.BLOCK_MIN[0] - block_dx, g.BLOCK_MIN[1] - block_dy, -40.0]),
        np.array([g.BLOCK_MAX[0] + block_dx, g.BLOCK_MAX[1] + block_dy, block_top + e + 0.3]),
    )
    # rail foot: below its 1:4 top, the rail up to `shift` closer (-y), raised by the error
    shift = tol + rail_yaw_mm
    above = e + 0.5
    slope = g.RAIL_FOOT_SLOPE
    # z <= EDGE_Z + slope (y + shift - EDGE_Y) + above  <=>  -slope y + z <= ...
    offset = g.RAIL_FOOT_EDGE_TOP_Z + slope * (shift - g.RAIL_FOOT_EDGE_Y) + above
    y0 = g.RAIL_FOOT_EDGE_Y - shift - e
    foot = HalfSpace(
        "rail_foot",
        np.array([0.0, -slope, 1.0]),
        offset * math.hypot(slope, 1.0),
        Box("rail_foot.within", np.array([lo_x, y0, -40.0]), np.array([hi_x, ROI_MAX[1] + 2.0, 40.0])),
    )
    # bolt top: inside the flat top, any height the top takes
    r_fit = 0.7 * flat_top_radius(cfg)
    top0 = nom.bolt_top_z0
    bolt_top = Cylinder(
        "bolt_top", np.zeros(2), r_fit, top0 - travel - spread["top_low"] - 3.0, top0 + spread["top_high"] + 5.0
    )  # inside the head's radius only its top is seen
    inset = tol + 0.6
    block_top_box = {
        "min": [g.BLOCK_MIN[0] + inset, g.BLOCK_MIN[1] + inset, g.BLOCK_MAX[2] - 1.5],
        "max": [g.BLOCK_MAX[0] - inset, g.BLOCK_MAX[1] - inset, g.BLOCK_MAX[2] + 1.5],
    }
    crop: list[Region] = [bolt, plate, block, foot]
    return {"crop": crop, "bolt_top": bolt_top, "block_top_box": block_top_box, "spread": spread}


def synth_template(
    cfg: FastenerConfig | None = None,
    *,
    name: str = "synthetic",
    standoff_mm: float = 600.0,
    projector_baseline_mm: float | None = None,
    scale: float = 1.0,
    voxel_mm: dict[str, float] | None = None,
):
    """A :class:`~cpd_viewer.template.Template` for ``cfg``'s fastener family.

    Part points: the nominal fastener at 0 degrees seen by the noise-free camera at the nominal
    pose for ``standoff_mm`` (with the projector's shadows), surfaces below 70 degrees incidence
    (``template_parts.render_template_parts``); plus the nominal clip centerline
    (``rod_centerline``, ~1 mm spacing) for the regional descriptors.
    """
    from cpd_viewer import __version__
    from cpd_viewer.synth.scanner import make_fastener, nominal_T_scan_template
    from cpd_viewer.synth.template_parts import render_template_parts
    from cpd_viewer.template import Box as TBox
    from cpd_viewer.template import Template

    cfg = cfg or FastenerConfig()
    regions = synth_regions(cfg)
    parts = render_template_parts(
        fastener_cfg=cfg,
        scale=scale,
        voxel_mm=voxel_mm,
        region_min=ROI_MIN,
        region_max=ROI_MAX,
        projector_baseline_mm=projector_baseline_mm,
        standoff_mm=standoff_mm,
    )
    parts["rod_centerline"] = make_fastener(None, cfg).state(0.0, "tighten", meshes=False).centerline[::2]
    meta = {
        "built_by": "cpd_viewer.synth.template_spec.synth_template",
        "cpd_viewer_version": __version__,
        "source": (
            f"synthetic fastener family (head {cfg.head_shape}, washer {cfg.washer}, clip {cfg.clip_layout}): "
            "the nominal fastener at 0 degrees seen by the noise-free camera (with its projector's shadows) "
            f"at the nominal pose ({standoff_mm:g} mm standoff); surfaces below 70 degrees incidence"
        ),
        "fastener": {k: v for k, v in asdict(cfg).items()},
        "height_spread_mm": regions["spread"],
        "standoff_mm": standoff_mm,
    }
    return Template(
        name=name,
        rod_radius_mm=float(cfg.rod_radius_mm),
        thread_pitch_mm=float(cfg.thread_pitch_mm),
        max_angle_deg=float(cfg.max_angle_deg),
        nominal_T_scan_template=nominal_T_scan_template(standoff_mm),
        parts=parts,
        registration_parts=("bolt", "base_plate", "insulation_block"),
        roi=TBox("roi", np.array(ROI_MIN), np.array(ROI_MAX)),
        crop_boxes=tuple(regions["crop"]),
        bolt_top_box=regions["bolt_top"],
        midpoint_gap={"slab_half_width_mm": 3.0, "block_top_box": regions["block_top_box"]},
        meta=meta,
        axis_part="bolt",
        plane_part="base_plate",
    )


class ScannerKeywords(TypedDict):
    """``synth_template``'s scanner keyword arguments."""

    standoff_mm: float
    projector_baseline_mm: float


def scanner_for_template(scanner: ScannerConfig) -> ScannerKeywords:
    """The scanner settings a template depends on (``synth_template`` keyword arguments)."""
    return {"standoff_mm": scanner.standoff_mm, "projector_baseline_mm": scanner.projector_baseline_mm}


__all__ = [
    "flat_top_radius",
    "head_outer_radius",
    "height_spread",
    "scanner_for_template",
    "synth_regions",
    "synth_template",
]
