"""``cpd-viewer template``: build a fastener template directory from boxes + a reference scan or the synthetic mesh.

BOXES.json holds everything of ``template.json`` (docs/design.md) except the part files::

    {"roi": {"min": [..], "max": [..]},
     "crop_boxes": [{"name": "bolt", "min": [..], "max": [..]}, ...],
     "bolt_top_box": {"min": [..], "max": [..]},
     "midpoint_gap": {"slab_half_width_mm": 3.0, "block_top_box": {"min": [..], "max": [..]}},
     "rod_radius_mm": 6.5, "thread_pitch_mm": 3.0, "max_angle_deg": 270,      (optional)
     "part_boxes": {"bolt": [{"min": .., "max": ..}], ...},                    (optional, --scan)
     "voxel_mm": {"bolt": 0.5, "base_plate": 1.5, "insulation_block": 0.5}}   (optional)

With ``--scan``, the points of the reference scan (taken to the template frame by
``--T-scan-template`` or the nominal pose) inside each part's boxes become that part; without
``part_boxes`` the crop boxes named bolt / base_plate / insulation_block are used.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

PARTS = ("bolt", "base_plate", "insulation_block")


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "template",
        help="build a fastener template (parts, crop boxes, ROI) from a reference scan or the synthetic WJ-8",
        description=__doc__.split("\n\n", 1)[1] if __doc__ else None,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", required=True, metavar="DIR", help="template directory to write (replaced atomically)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--mesh-from-synth", action="store_true",
                     help="part points from the synthetic WJ-8 (nominal fastener at 0 degrees, as the camera sees it)")
    src.add_argument("--scan", metavar="REF_SCAN",
                     help="part points from a reference scan (any format load_scan reads)")
    p.add_argument("--boxes", required=True, metavar="BOXES.json",
                   help="ROI, crop boxes, bolt-top box (template frame, mm)")
    p.add_argument("--name", default="WJ-8", help="template name (default WJ-8)")
    p.add_argument("--units", default="mm", help="units of --scan (mm, m, ... or auto; default mm)")
    p.add_argument("--T-scan-template", dest="T_scan_template", type=float, nargs=16, metavar="T",
                   help="pose of the template frame in the reference scan, 16 numbers row-major (default: nominal)")
    p.add_argument("--scale", type=float, default=1.0, help="--mesh-from-synth render resolution (default 1)")
    p.set_defaults(func=run)
    return p


def _boxes_spec(path: str) -> dict[str, Any]:
    import json
    from pathlib import Path

    from cpd_viewer.errors import TemplateError

    try:
        spec = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as err:
        raise TemplateError(f"{path}: cannot read ({err.strerror or err})") from err
    except json.JSONDecodeError as err:
        raise TemplateError(f"{path}: not valid JSON ({err})") from err
    if not isinstance(spec, dict):
        raise TemplateError(f"{path}: expected a JSON object")
    for key in ("roi", "crop_boxes", "bolt_top_box"):
        if key not in spec:
            raise TemplateError(f"{path}: missing {key!r}")
    return spec


def check_spec(spec: dict[str, Any], where: str):
    """The spec's boxes as ``Box`` objects: (roi, crop boxes, bolt-top box); raises TemplateError."""
    from cpd_viewer.errors import TemplateError
    from cpd_viewer.template import _box

    if not isinstance(spec.get("crop_boxes"), list) or not spec["crop_boxes"]:
        raise TemplateError(f"{where}: 'crop_boxes' must be a non-empty list of boxes")
    roi = _box(spec["roi"], "roi", where)
    crop = tuple(_box(b, b.get("name", f"box{i}"), where) for i, b in enumerate(spec["crop_boxes"]))
    top = _box(spec["bolt_top_box"], "bolt_top_box", where)
    mg = spec.get("midpoint_gap", {})
    if "block_top_box" in mg:
        _box(mg["block_top_box"], "block_top_box", where)
    for name, boxes in spec.get("part_boxes", {}).items():
        for i, b in enumerate(boxes):
            _box(b, f"{name}[{i}]", where)
    return roi, crop, top


def build_template(
    spec: dict[str, Any],
    parts: dict[str, Any],
    *,
    name: str,
    where: str,
    meta: dict[str, Any] | None = None,
):
    """A :class:`~cpd_viewer.template.Template` from a boxes spec and part points (template frame)."""
    import numpy as np

    from cpd_viewer.errors import TemplateError
    from cpd_viewer.synth.scanner import NOMINAL_T_SCAN_TEMPLATE
    from cpd_viewer.template import Template

    roi, crop, top = check_spec(spec, where)
    empty = [n for n, pts in parts.items() if len(pts) < 10]
    if empty:
        raise TemplateError(f"{where}: parts {empty} have fewer than 10 points (boxes or pose wrong?)")
    mg = dict(spec.get("midpoint_gap", {}))
    reg = tuple(spec.get("registration_parts", list(parts)))
    return Template(
        name=name,
        rod_radius_mm=float(spec.get("rod_radius_mm", 6.5)),
        thread_pitch_mm=float(spec.get("thread_pitch_mm", 3.0)),
        max_angle_deg=float(spec.get("max_angle_deg", 270.0)),
        nominal_T_scan_template=np.asarray(spec.get("nominal_T_scan_template", NOMINAL_T_SCAN_TEMPLATE), float),
        parts={k: np.asarray(v, float) for k, v in parts.items()},
        registration_parts=reg,
        roi=roi,
        crop_boxes=crop,
        bolt_top_box=top,
        midpoint_gap=mg,
        meta=meta or {},
    )


def parts_from_scan(points_scan, T_scan_template, spec: dict[str, Any], where: str) -> dict[str, Any]:
    """Template-frame points of each part: scan points inside the part's boxes, thinned."""
    import numpy as np

    from cpd_viewer.synth.template_parts import DEFAULT_VOXEL_MM, voxel_centroids
    from cpd_viewer.template import _box
    from cpd_viewer.types import invert_transform, transform_points

    p_t = transform_points(invert_transform(np.asarray(T_scan_template, float)), np.asarray(points_scan, float))
    part_boxes = spec.get("part_boxes")
    if part_boxes is None:
        part_boxes = {n: [b for b in spec["crop_boxes"] if b.get("name") == n] for n in PARTS}
    vox = {**DEFAULT_VOXEL_MM, **spec.get("voxel_mm", {})}
    out = {}
    for name, boxes in part_boxes.items():
        inside = np.zeros(len(p_t), bool)
        for i, b in enumerate(boxes):
            inside |= _box(b, f"{name}[{i}]", where).contains(p_t)
        out[name] = voxel_centroids(p_t[inside], float(vox.get(name, 0.5)))
    return out


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from cpd_viewer import __version__
    from cpd_viewer.synth.scanner import NOMINAL_T_SCAN_TEMPLATE
    from cpd_viewer.template import save_template
    from cpd_viewer.types import as_transform

    spec = _boxes_spec(args.boxes)
    check_spec(spec, str(args.boxes))  # fail before any rendering
    meta: dict[str, Any] = {"built_by": "cpd-viewer template", "cpd_viewer_version": __version__,
                            "boxes": str(args.boxes)}
    if args.mesh_from_synth:
        from cpd_viewer.synth.template_parts import render_template_parts

        roi = spec["roi"]
        parts = render_template_parts(
            scale=args.scale, voxel_mm=spec.get("voxel_mm"), region_min=roi["min"], region_max=roi["max"]
        )
        meta["source"] = (
            "synthetic WJ-8: the nominal fastener at 0 degrees seen by the noise-free camera (with its projector's "
            "shadows) at the nominal pose; surfaces below 70 degrees incidence"
        )
        meta["voxel_mm"] = spec.get("voxel_mm", {})
        # The nominal clip centerline (a polyline, not a registration part): the regional
        # descriptors bin centerline points by arc length along it.
        from cpd_viewer.synth import make_fastener

        polyline = make_fastener(None).state(0.0, "tighten").centerline
        parts["rod_centerline"] = polyline[:: max(1, int(round(1.0 / 0.5)))]  # ~1 mm spacing
    else:
        from cpd_viewer.io import load_scan

        scan = load_scan(args.scan, units=args.units)
        T = NOMINAL_T_SCAN_TEMPLATE if args.T_scan_template is None else as_transform(
            np.asarray(args.T_scan_template, float).reshape(4, 4), "--T-scan-template"
        )
        parts = parts_from_scan(scan.points, T, spec, args.boxes)
        meta["source"] = f"reference scan {args.scan}"
        meta["T_scan_template"] = np.asarray(T).tolist()
    tpl = build_template(spec, parts, name=args.name, where=str(args.boxes), meta=meta)
    out = save_template(tpl, args.out)
    counts = ", ".join(f"{k} {len(v)}" for k, v in tpl.parts.items())
    print(f"wrote template {tpl.name!r} to {out}: {counts} points; {len(tpl.crop_boxes)} crop boxes", file=sys.stdout)
    return 0
