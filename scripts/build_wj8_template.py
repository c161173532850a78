#!/usr/bin/env python
"""Rebuild the shipped WJ-8 template: ``scripts/wj8_boxes.json`` and ``assets/templates/wj8/``.

    .venv/bin/python scripts/build_wj8_template.py    # writes the boxes JSON, then the template

The boxes are derived here from the WJ-8 geometry of ``docs/design.md`` (template frame, mm) with
explicit margins; the part points come from ``cpd-viewer template --mesh-from-synth`` (the nominal
fastener at 0 degrees as the camera sees it). ``tests/test_template.py`` checks the boxes on
synthetic scans at all seven angles.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

BOXES_JSON = REPO / "scripts" / "wj8_boxes.json"
TEMPLATE_DIR = REPO / "assets" / "templates" / "wj8"

# Margins (mm / degrees), from the synthetic scanner's tolerances and the registration's error.
ICP_MM = 1.0
"""Registration error the boxes tolerate (the registered frame may be off by about this)."""
WASHER_OFFSET_MM = 0.4
"""FastenerConfig.washer_offset_tol_mm."""
PART_SHIFT_MM = 1.0
"""FastenerConfig.placement_tol_mm (block and rail position)."""
RAIL_YAW_SHIFT_MM = 1.0
"""Rail yaw (+-0.5 degrees) moves its edge by up to ~1 mm across the ROI (x = +-110)."""
GROWN = 25.0
"""PreprocessConfig.roi_margin_mm: boxes reaching the ROI's border extend beyond it by this."""

# WJ-8 geometry (docs/design.md and cpd_viewer.synth.geometry).
WASHER_R = 26.0
TRAVEL_MAX_MM = 2.25
"""Bolt travel at 270 degrees (3 mm pitch)."""
SPREAD_LOW_MM, SPREAD_HIGH_MM = 1.2, 1.9
"""How far below / above nominal the washer and bolt head of a synthetic fastener sit at 0 degrees
(-1.18 / +1.83 mm over 1000 fasteners drawn with the default FastenerConfig)."""


def _nominal_heights() -> tuple[float, float]:
    """(washer bottom, bolt top) of the nominal synthetic fastener at 0 degrees."""
    from cpd_viewer.synth import make_fastener

    f = make_fastener(None)
    return f.washer_bottom_z0, f.bolt_top_z0


BLOCK = ((-45.0, 18.0, 0.0), (45.0, 40.0, 20.0))
BLOCK_HEIGHT_TOL = 0.2
FOOT_EDGE_Y, FOOT_EDGE_Z, FOOT_SLOPE = 40.0, 15.0, 0.25
ROI = {"min": [-110.0, -100.0, -5.0], "max": [110.0, 85.0, 70.0]}


def _box(name: str, lo, hi) -> dict:
    return {"name": name, "min": [round(float(v), 3) for v in lo], "max": [round(float(v), 3) for v in hi]}


def washer_staircase(radius: float, z0: float, z1: float, steps: int = 16) -> list[dict]:
    """Boxes whose union covers the disc of ``radius`` about the bolt axis (corners <= 5 % out)."""
    out = []
    phis = [math.radians(90.0 * i / steps) for i in range(steps + 1)]
    for i in range(steps):
        hx = radius * math.cos(phis[i])
        hy = radius * math.sin(phis[i + 1])
        out.append(_box("bolt", (-hx, -hy, z0), (hx, hy, z1)))
    return out


def foot_steps(y0: float, y1: float, step: float, above_mm: float, shift_mm: float) -> list[dict]:
    """Stepped boxes under the rail foot's 1:4 top: each ``above_mm`` over the highest foot point
    of its y range when the rail is up to ``shift_mm`` closer (towards -y)."""
    lo_x, hi_x = ROI["min"][0] - GROWN - 5.0, ROI["max"][0] + GROWN + 5.0
    out = []
    y = y0
    while y < y1 - 1e-9:
        y_hi = min(y + step, y1)
        z_top = FOOT_EDGE_Z + FOOT_SLOPE * max(0.0, y_hi + shift_mm - FOOT_EDGE_Y) + above_mm
        out.append(_box("rail_foot", (lo_x, y, -40.0), (hi_x, y_hi, z_top)))
        y = y_hi
    return out


def wj8_boxes() -> dict:
    """The WJ-8 boxes spec (``cpd-viewer template --boxes``), template frame, mm."""
    lo_x, hi_x = ROI["min"][0] - GROWN - 5.0, ROI["max"][0] + GROWN + 5.0
    lo_y = ROI["min"][1] - GROWN - 5.0
    washer_z0, top_z0 = _nominal_heights()
    washer_lowest = washer_z0 - TRAVEL_MAX_MM - SPREAD_LOW_MM
    r_bolt = WASHER_R + WASHER_OFFSET_MM + ICP_MM
    block_dx = PART_SHIFT_MM + 0.3 + ICP_MM  # shift, yaw at the block's ends, registration
    block_dy = PART_SHIFT_MM + RAIL_YAW_SHIFT_MM * 0.6 + ICP_MM
    block_top = BLOCK[1][2] + BLOCK_HEIGHT_TOL
    crop = [
        *washer_staircase(r_bolt, washer_lowest - ICP_MM - 0.3, ROI["max"][2] + GROWN),
        _box("base_plate", (lo_x, lo_y, -40.0), (hi_x, FOOT_EDGE_Y + 1.0, 2.5)),
        _box(
            "insulation_block",
            (BLOCK[0][0] - block_dx, BLOCK[0][1] - block_dy, -40.0),
            (BLOCK[1][0] + block_dx, BLOCK[1][1] + block_dy, block_top + ICP_MM + 0.3),
        ),
        *foot_steps(
            FOOT_EDGE_Y - PART_SHIFT_MM - RAIL_YAW_SHIFT_MM - ICP_MM,
            ROI["max"][1] + 2.0,  # the crop stage applies the ROI itself
            2.0,
            above_mm=ICP_MM + 0.5,
            shift_mm=PART_SHIFT_MM + RAIL_YAW_SHIFT_MM,
        ),
    ]
    inset = PART_SHIFT_MM + 0.6  # block shift and yaw: stay on its top
    return {
        "rod_radius_mm": 6.5,
        "thread_pitch_mm": 3.0,
        "max_angle_deg": 270,
        "registration_parts": ["bolt", "base_plate", "insulation_block"],
        "roi": ROI,
        "crop_boxes": crop,
        "bolt_top_box": {  # inside the head's flat top (radius 18) with margin; all angles, all fasteners
            "min": [-12.0, -12.0, round(top_z0 - TRAVEL_MAX_MM - SPREAD_LOW_MM - 1.5, 2)],
            "max": [12.0, 12.0, round(top_z0 + SPREAD_HIGH_MM + 1.5, 2)],
        },
        "midpoint_gap": {
            "slab_half_width_mm": 3.0,
            "block_top_box": {
                "min": [BLOCK[0][0] + inset, BLOCK[0][1] + inset, BLOCK[1][2] - 1.5],
                "max": [BLOCK[1][0] - inset, BLOCK[1][1] - inset, BLOCK[1][2] + 1.5],
            },
        },
        "voxel_mm": {"bolt": 0.5, "base_plate": 1.5, "insulation_block": 0.5},
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(TEMPLATE_DIR), help="template directory (default assets/templates/wj8)")
    ap.add_argument("--boxes", default=str(BOXES_JSON), help="where to write the boxes JSON")
    args = ap.parse_args(argv)
    spec = wj8_boxes()
    Path(args.boxes).write_text(json.dumps(spec, indent=2) + "\n", encoding="utf-8")
    from cpd_viewer.commands import template

    parser = argparse.ArgumentParser()
    template.register(parser.add_subparsers())
    boxes = os.path.relpath(args.boxes, REPO)  # recorded in template.json: keep it repo-relative
    os.chdir(REPO)
    ns = parser.parse_args(["template", "--out", args.out, "--mesh-from-synth", "--boxes", boxes, "--name", "WJ-8"])
    return template.run(ns)


if __name__ == "__main__":
    raise SystemExit(main())
