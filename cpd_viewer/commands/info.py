"""``cpd-viewer info SCAN``: what a scan file holds, as the loader sees it (format, counts, bounds, units)."""

from __future__ import annotations

import argparse
from typing import Any

UNIT_CHOICES = ("auto", "mm", "cm", "m", "um", "in")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "info",
        help="print a scan file's format, point count, NaN/inf dropped, bounds (mm) and the units chosen",
        description="Read a scan (PLY, PCD, XYZ/TXT/CSV, NPY/NPZ, LAS/LAZ) and report what was loaded.",
    )
    p.add_argument("scan", metavar="SCAN", help="the scan file")
    p.add_argument(
        "--units",
        default="auto",
        choices=UNIT_CHOICES,
        help="the file's length unit (default auto: largest extent < 10 means metres, else millimetres)",
    )
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=run)


def scan_report(scan: Any) -> dict[str, Any]:
    """The facts ``info`` prints, as a JSON-ready dict (lengths in mm)."""
    lo, hi = scan.bounds()
    report: dict[str, Any] = {
        "file": str(scan.path),
        "format": scan.format,
        "points": int(scan.n_points),
        "points_in_file": int(scan.n_input),
        "nonfinite_dropped": int(scan.n_nonfinite),
        "organized": list(scan.organized_shape) if scan.organized_shape else None,
        "bounds_min_mm": [float(v) for v in lo],
        "bounds_max_mm": [float(v) for v in hi],
        "extent_mm": [float(v) for v in hi - lo],
        "units_in_file": scan.units_in_file,
        "scale_to_mm": float(scan.scale_to_mm),
        "units_reason": scan.units_reason,
        "colors": scan.colors is not None,
        "intensity": scan.intensity is not None,
    }
    return report


def _fmt3(v: list[float]) -> str:
    return "(" + ", ".join(f"{x:.3f}" for x in v) + ")"


def format_report(r: dict[str, Any]) -> str:
    """Human-readable lines of ``scan_report``."""
    points = f"{r['points']:,}"
    if r["organized"]:
        h, w = r["organized"]
        points += f" (organized grid {h} x {w} = {h * w:,} pixels)"
    lines = [
        f"file:       {r['file']}",
        f"format:     {r['format']}",
        f"points:     {points}",
        f"NaN/inf:    {r['nonfinite_dropped']:,} dropped (of {r['points_in_file']:,} in the file)",
        f"bounds min: {_fmt3(r['bounds_min_mm'])} mm",
        f"bounds max: {_fmt3(r['bounds_max_mm'])} mm",
        f"extent:     {_fmt3(r['extent_mm'])} mm",
        f"units:      {r['units_in_file']} (x{r['scale_to_mm']:g} to mm); {r['units_reason']}",
        f"colour:     {'yes' if r['colors'] else 'no'}",
        f"intensity:  {'yes' if r['intensity'] else 'no'}",
    ]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import json

    from cpd_viewer.io import load_scan

    scan = load_scan(args.scan, units=args.units)  # ScanLoadError -> one line from cli.main
    report = scan_report(scan)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(format_report(report))
    return 0
