"""``cpd-viewer template``: build a fastener template (from CAD meshes, a reference scan or the
synthetic WJ-8), and ``cpd-viewer template check`` it on scans.

Sources (one of them; ``docs/design.md`` has the template format):

  --cad NAME=FILE ...   CAD parts as meshes (PLY, STL, OBJ, OFF, GLB) in any frame and units:
                        bolt, base_plate, insulation_block (required), washer, rail, clip
                        (the nominal clip centerline and bar radius: a tube fit; or --centerline),
                        other (occluders). --frame maps the CAD axes to the template's, --origin
                        puts its origin (default: found, on the bolt axis at the plate top),
                        --cad-units (default: the file's own, else from the extent).
  --scan REF            a reference scan of a fastener of the type at 0 degrees; its pose is
                        found by registering it against --cad (or --like DIR, an existing
                        template), or refined from --T-scan-template / the nominal pose with
                        --boxes; the parts and the clip centerline are measured on it.
  --mesh-from-synth     the synthetic WJ-8 (with --boxes; scripts/build_wj8_template.py).

BOXES.json (--boxes) holds what ``template.json`` holds except the part files: the ROI, the
removal regions (``crop_boxes``: boxes, cylinders, oriented boxes, half-spaces, near-part;
``core/regions.py``), the bolt-top region, the midpoint-gap block box and the constants::

    {"roi": {"min": [..], "max": [..]},
     "crop_boxes": [{"name": "bolt", "type": "cylinder", "center": [0, 0], "radius": 27.4,
                     "z": [32.6, 95]}, {"name": "base_plate", "min": [..], "max": [..]}, ...],
     "bolt_top_box": {"min": [..], "max": [..]},
     "midpoint_gap": {"slab_half_width_mm": 3.0, "block_top_box": {"min": [..], "max": [..]}},
     "rod_radius_mm": 6.5, "thread_pitch_mm": 3.0, "max_angle_deg": 270,      (optional)
     "part_boxes": {"bolt": [{"min": .., "max": ..}], ...},                    (optional, --scan)
     "voxel_mm": {"bolt": 0.5, "base_plate": 1.5, "insulation_block": 0.5}}   (optional)

With --cad, a BOXES.json's entries replace the fitted ones (only those it has).

  cpd-viewer template check DIR SCAN... [--report OUT]   registration fit against the visible
                        points, points per region, rod points, leaked part points, clip
                        coverage, bolt-top plane inliers per scan: pass / warn / fail with
                        reasons, a report (JSON, Markdown) and crop images.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

PARTS = ("bolt", "base_plate", "insulation_block")

EXIT_CHECK_FAILED = 3
"""``template check``: exit status when a scan fails the check (1 is bad input)."""


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    from cpd_viewer.commands import add_pipeline_options

    p = subparsers.add_parser(
        "template",
        help="build a fastener template (CAD meshes, a reference scan or the synthetic WJ-8); 'template check' it",
        description=__doc__.split("\n\n", 1)[1] if __doc__ else None,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--out", metavar="DIR", help="template directory to write (replaced atomically; other files in it stay)"
    )
    p.add_argument(
        "--mesh-from-synth",
        action="store_true",
        help="part points from the synthetic WJ-8 (nominal fastener at 0 degrees, as the camera sees it)",
    )
    p.add_argument(
        "--scan", metavar="REF_SCAN", help="a reference scan (any format load_scan reads) of a fastener at 0 degrees"
    )
    p.add_argument(
        "--cad",
        action="append",
        default=[],
        metavar="NAME=FILE",
        help="a CAD part mesh (repeatable): bolt, washer, base_plate, insulation_block, rail, clip, other",
    )
    p.add_argument("--like", metavar="TEMPLATE_DIR", help="--scan: register against this template and use its regions")
    p.add_argument("--boxes", metavar="BOXES.json", help="ROI, removal regions, bolt-top region (template frame, mm)")
    p.add_argument(
        "--name", help="template name (default: WJ-8 for --mesh-from-synth and --scan, the --out folder's for --cad)"
    )
    p.add_argument("--units", default="mm", help="units of --scan (mm, m, ... or auto; default mm)")
    p.add_argument(
        "--T-scan-template",
        dest="T_scan_template",
        type=float,
        nargs=16,
        metavar="T",
        help="--scan: approximate pose of the template frame in the scan, 16 numbers row-major "
        "(default: the nominal pose); refined from the scan",
    )
    p.add_argument("--scale", type=float, default=1.0, help="--mesh-from-synth render resolution (default 1)")
    cad = p.add_argument_group("CAD (--cad)")
    cad.add_argument(
        "--cad-units",
        default="auto",
        help="units of the mesh files: mm, cm, m, in, ... or auto "
        "(default: the file's own, glTF is metres; else from the extent)",
    )
    cad.add_argument(
        "--frame",
        help="CAD axes -> template axes: an axis mapping 'x,-z,y' (the CAD axes that become "
        "template x, y, z), 16 numbers of T_template_cad (row-major, translation in mm; write "
        "--frame=-0.5,... when the first is negative) or a file holding either (.txt / .json)",
    )
    cad.add_argument(
        "--origin",
        help="auto (the bolt axis at the base plate's top; default with an axis mapping), "
        "keep (the frame's translation; default with a matrix) or X,Y,Z (CAD coordinates)",
    )
    cad.add_argument(
        "--centerline",
        metavar="FILE",
        help="the nominal clip centerline as an ordered point file "
        "(CAD frame and units) instead of the clip mesh's tube fit",
    )
    cad.add_argument("--rod-radius-mm", type=float, help="the clip's bar radius (default: fitted to the clip mesh)")
    cad.add_argument("--thread-pitch-mm", type=float, help="bolt thread pitch (default 3)")
    cad.add_argument("--max-angle-deg", type=float, help="bolt angle at full tightness (default 270)")
    cad.add_argument(
        "--standoff-mm", type=float, default=600.0, help="nominal camera height above the base plate (default 600)"
    )
    cad.add_argument(
        "--projector-baseline-mm",
        type=float,
        default=120.0,
        help="projector offset from the camera along scan +x (default 120; 0 = none)",
    )
    cad.add_argument(
        "--margin",
        action="append",
        default=[],
        metavar="NAME=MM",
        help="a region tolerance (repeatable): registration_error_mm, placement_tol_mm, "
        "placement_tol_deg, height_tol_mm, block_height_tol_mm, washer_clearance_mm, roi_mm, "
        "roi_growth_mm",
    )
    sub = p.add_subparsers(dest="template_action", metavar="{check}")
    c = sub.add_parser(
        "check",
        help="check a template on scans: pass / warn / fail per scan, report and crop images",
        description="Run the pipeline with the template on each scan and report, per scan: "
        "registration fitness and RMSE against the template's visible points, points each removal "
        "region removed, rod points kept, part points leaking into the rod set, clip coverage along "
        "the nominal centerline, bolt-top plane inliers; pass / warn / fail with the reasons. Exit "
        "status 3 when a scan fails.",
    )
    c.add_argument("template_dir", metavar="DIR", help="template directory")
    c.add_argument("scans", nargs="+", metavar="SCAN", help="scan files")
    c.add_argument("--report", metavar="OUT", help="write report.json, report.md and crop images (PNG) here")
    c.add_argument(
        "--images",
        choices=("all", "problems", "none"),
        default="all",
        help="crop images for every scan (default), for those that warn or fail (and the first), or none",
    )
    c.add_argument("--units", default="auto", help="units of the scan files (default auto)")
    c.add_argument("--manifest", metavar="CSV", help="a synthetic manifest: registration errors against the true pose")
    add_pipeline_options(c)
    c.set_defaults(func=run_check)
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
    return spec


def _require(spec: dict[str, Any], path: str, keys: tuple[str, ...] = ("roi", "crop_boxes", "bolt_top_box")) -> None:
    from cpd_viewer.errors import TemplateError

    for key in keys:
        if key not in spec:
            raise TemplateError(f"{path}: missing {key!r}")


def _region(d: Any, name: str, where: str, parts: dict[str, Any] | None = None):
    """A spec's region entry (any ``core.regions`` type; near-part regions bound to ``parts``
    when given); raises TemplateError naming the file and the region."""
    from cpd_viewer.core.regions import region_from_json
    from cpd_viewer.errors import TemplateError

    try:
        r = region_from_json(d, name)
        if parts is not None and hasattr(r, "bound"):
            r = r.bound(parts)
        return r
    except ValueError as err:
        raise TemplateError(f"{where}: {err}") from err


def check_spec(spec: dict[str, Any], where: str):
    """The spec's regions: (roi box, removal regions, bolt-top region); raises TemplateError.

    Entries of any region type (``core.regions``); entries without a ``type`` are boxes."""
    from cpd_viewer.errors import TemplateError
    from cpd_viewer.template import _box

    if not isinstance(spec.get("crop_boxes"), list) or not spec["crop_boxes"]:
        raise TemplateError(f"{where}: 'crop_boxes' must be a non-empty list of regions")
    roi = _box(spec["roi"], "roi", where)
    crop = tuple(
        _region(b, b.get("name", f"box{i}") if isinstance(b, dict) else f"box{i}", where)
        for i, b in enumerate(spec["crop_boxes"])
    )
    top = _region(spec["bolt_top_box"], "bolt_top_box", where)
    mg = spec.get("midpoint_gap", {})
    if "block_top_box" in mg:
        _box(mg["block_top_box"], "block_top_box", where)
    for name, boxes in spec.get("part_boxes", {}).items():
        for i, b in enumerate(boxes):
            _region(b, f"{name}[{i}]", where)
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


def part_regions(spec: dict[str, Any], where: str) -> dict[str, list]:
    """Part name -> the regions its points are cut from a scan with: ``part_boxes``, else the
    removal regions named like the parts."""
    part_boxes = spec.get("part_boxes")
    if part_boxes is None:
        part_boxes = {n: [b for b in spec["crop_boxes"] if isinstance(b, dict) and b.get("name") == n] for n in PARTS}
    return {
        name: [_region(b, f"{name}[{i}]", where) for i, b in enumerate(boxes)] for name, boxes in part_boxes.items()
    }


def parts_from_scan(points_scan, T_scan_template, spec: dict[str, Any], where: str) -> dict[str, Any]:
    """Template-frame points of each part: scan points inside the part's regions, thinned."""
    from cpd_viewer.synth.template_parts import DEFAULT_VOXEL_MM
    from cpd_viewer.templates.scan_route import parts_in_regions

    vox = {**DEFAULT_VOXEL_MM, **spec.get("voxel_mm", {})}
    return parts_in_regions(points_scan, T_scan_template, part_regions(spec, where), vox)


def apply_spec(tpl, spec: dict[str, Any], where: str):
    """``tpl`` with the regions and constants a boxes spec gives replacing its own."""
    from dataclasses import replace

    from cpd_viewer.template import _box

    changes: dict[str, Any] = {}
    if "roi" in spec:
        changes["roi"] = _box(spec["roi"], "roi", where)
    if "crop_boxes" in spec:
        changes["crop_boxes"] = tuple(
            _region(b, b.get("name", f"box{i}") if isinstance(b, dict) else f"box{i}", where, tpl.parts)
            for i, b in enumerate(spec["crop_boxes"])
        )
    if "bolt_top_box" in spec:
        changes["bolt_top_box"] = _region(spec["bolt_top_box"], "bolt_top_box", where, tpl.parts)
    if "midpoint_gap" in spec:
        changes["midpoint_gap"] = dict(spec["midpoint_gap"])
    for k in ("rod_radius_mm", "thread_pitch_mm", "max_angle_deg"):
        if k in spec:
            changes[k] = float(spec[k])
    return replace(tpl, **changes)


def _meta() -> dict[str, Any]:
    """What ``template.json``'s meta starts with (no time stamps or commits: a rebuild from the
    same inputs is byte for byte the same, and so is the template's fingerprint)."""
    from cpd_viewer import __version__

    return {"built_by": "cpd-viewer template", "cpd_viewer_version": __version__}


def cad_template(args: argparse.Namespace, name: str, meta: dict[str, Any]):
    """The template of ``--cad`` (and its options), not yet written."""
    from dataclasses import replace

    import numpy as np

    from cpd_viewer.synth.config import ScannerConfig
    from cpd_viewer.templates.cad import (
        CAD_PARTS,
        TEMPLATE_PARTS,
        CadTemplateInputs,
        Margins,
        template_from_meshes,
    )
    from cpd_viewer.templates.mesh_io import (
        load_assembly,
        load_polyline,
        parse_cad_args,
    )

    margins = Margins()
    for item in args.margin:
        key, sep, val = item.partition("=")
        if not sep or key.strip() not in Margins.field_names():
            raise ValueError(f"--margin {item!r}: expected NAME=MM with NAME one of {', '.join(Margins.field_names())}")
        try:
            margins = replace(margins, **{key.strip(): float(val)})
        except ValueError as err:
            raise ValueError(f"--margin {item!r}: {err}") from None
    files = parse_cad_args(args.cad)
    unknown = sorted(set(files) - set(CAD_PARTS))
    if unknown:
        raise ValueError(f"--cad: unknown CAD part(s) {', '.join(unknown)} (known: {', '.join(CAD_PARTS)})")
    missing = [n for n in TEMPLATE_PARTS if n not in files]
    if missing:
        raise ValueError(f"--cad: missing CAD part(s) {', '.join(missing)} (--cad NAME=FILE)")
    asm = load_assembly(files, units=args.cad_units, frame=args.frame, origin=args.origin)
    centerline = None
    if args.centerline:
        first = next(iter(asm.scale_to_mm.values()))
        centerline = asm.to_template(load_polyline(args.centerline), first)
    scanner = ScannerConfig(standoff_mm=args.standoff_mm, projector_baseline_mm=args.projector_baseline_mm)
    spec = _boxes_spec(args.boxes) if args.boxes else {}
    inputs = CadTemplateInputs(
        name=name,
        thread_pitch_mm=float(args.thread_pitch_mm or spec.get("thread_pitch_mm", 3.0)),
        max_angle_deg=float(args.max_angle_deg or spec.get("max_angle_deg", 270.0)),
        rod_radius_mm=args.rod_radius_mm,
        centerline=None if centerline is None else np.asarray(centerline, float),
        scanner=scanner,
        margins=margins,
        voxel_mm=dict(spec.get("voxel_mm", {})),
        meta={**meta, "source": "CAD meshes", "cad": asm.meta},
    )
    tpl = template_from_meshes(asm.parts, inputs)
    return apply_spec(tpl, spec, str(args.boxes)) if spec else tpl


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from cpd_viewer.errors import TemplateError
    from cpd_viewer.template import save_template
    from cpd_viewer.types import as_transform

    if not args.out:
        raise TemplateError("template: give --out DIR (or 'template check DIR SCAN...')")
    sources = [s for s, on in (("--mesh-from-synth", args.mesh_from_synth), ("--scan", args.scan)) if on]
    if len(sources) > 1 or (args.mesh_from_synth and args.cad):
        raise TemplateError("template: give one source: --cad, --scan or --mesh-from-synth")
    if not sources and not args.cad:
        raise TemplateError("template: give a source: --cad NAME=FILE ..., --scan REF_SCAN or --mesh-from-synth")
    meta = _meta()
    spec: dict[str, Any] = {}
    if args.boxes:
        spec = _boxes_spec(args.boxes)
        meta["boxes"] = str(args.boxes)
    if args.mesh_from_synth:
        if not args.boxes:
            raise TemplateError("template --mesh-from-synth: give --boxes BOXES.json")
        _require(spec, args.boxes)
        check_spec(spec, str(args.boxes))  # fail before any rendering
        from cpd_viewer.synth import make_fastener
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
        polyline = make_fastener(None).state(0.0, "tighten").centerline
        parts["rod_centerline"] = polyline[:: max(1, round(1.0 / 0.5))]  # ~1 mm spacing
        tpl = build_template(spec, parts, name=args.name or "WJ-8", where=str(args.boxes), meta=meta)
    elif args.scan:
        from pathlib import Path

        from cpd_viewer.config import PipelineConfig
        from cpd_viewer.io import load_scan
        from cpd_viewer.synth.scanner import NOMINAL_T_SCAN_TEMPLATE
        from cpd_viewer.templates.scan_route import template_from_scan

        name = args.name or "WJ-8"
        T_guess = (
            None
            if args.T_scan_template is None
            else as_transform(np.asarray(args.T_scan_template, float).reshape(4, 4), "--T-scan-template")
        )
        reference = regions = None
        if args.cad:
            reference = cad_template(args, f"{name} (CAD)", {})
            meta["registered_against"] = "the CAD meshes' template"
        elif args.like:
            from cpd_viewer.template import load_template

            reference = load_template(args.like)
            meta["registered_against"] = str(args.like)
        elif args.boxes:
            _require(spec, args.boxes)
            roi, crop, top = check_spec(spec, str(args.boxes))
            regions = {
                "roi": roi,
                "crop": crop,
                "bolt_top": top,
                "midpoint_gap": dict(spec.get("midpoint_gap", {})),
                "part_regions": part_regions(spec, str(args.boxes)),
                "constants": {k: spec[k] for k in ("rod_radius_mm", "thread_pitch_mm", "max_angle_deg") if k in spec},
                "nominal_T_scan_template": spec.get("nominal_T_scan_template", NOMINAL_T_SCAN_TEMPLATE),
            }
        else:
            raise TemplateError(
                "template --scan: give --cad (coarse registration against the CAD), --like "
                "TEMPLATE_DIR or --boxes BOXES.json (with the approximate pose)"
            )
        scan = load_scan(args.scan, units=args.units)
        meta["source"] = f"reference scan {args.scan}"
        try:
            tpl, info = template_from_scan(
                scan,
                name=name,
                cfg=PipelineConfig(),
                reference=reference,
                regions=regions,
                T_guess=T_guess,
                voxel_mm=spec.get("voxel_mm"),
                meta=meta,
            )
        except ValueError as err:
            raise TemplateError(f"{Path(args.scan)}: {err}") from err
        if spec and reference is not None:
            tpl = apply_spec(tpl, spec, str(args.boxes))
        meta["T_scan_template"] = info["T_scan_template"]
    else:
        from pathlib import Path

        tpl = cad_template(args, args.name or Path(args.out).resolve().name, meta)
    out = save_template(tpl, args.out)
    counts = ", ".join(f"{k} {len(v)}" for k, v in tpl.parts.items())
    kinds = ", ".join(f"{r.name} ({r.kind})" for r in tpl.crop_boxes)
    print(f"wrote template {tpl.name!r} to {out}: {counts} points; removal regions {kinds}", file=sys.stdout)
    return 0


def run_check(args: argparse.Namespace) -> int:
    from pathlib import Path

    from cpd_viewer.commands import pipeline_config_from_args
    from cpd_viewer.template import load_template
    from cpd_viewer.templates.report import (
        check_template,
        truth_poses_from_manifest,
        write_report,
    )

    cfg = pipeline_config_from_args(args)
    tpl = load_template(args.template_dir)
    truth = truth_poses_from_manifest(args.manifest) if args.manifest else {}
    report = check_template(
        tpl,
        [Path(s) for s in args.scans],
        cfg,
        units=args.units,
        truth=truth,
        keep_view=bool(args.report) and args.images != "none",
    )
    for line in report.lines():
        print(line, file=sys.stdout)
    if args.report:
        out = write_report(report, args.report, tpl, images=args.images)
        print(f"wrote {out}", file=sys.stdout)
    return EXIT_CHECK_FAILED if report.status == "fail" else 0
