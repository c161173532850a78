#!/usr/bin/env python
"""Rebuild the shipped hex-flange template, its source meshes and its check report.

    .venv/bin/python scripts/build_hex_flange_template.py            # meshes, template, check report
    .venv/bin/python scripts/build_hex_flange_template.py --no-meshes # template and report from the shipped meshes

A second fastener type: a hex head (36 mm across flats, 30 degree top chamfer) with an
integrated flange (r 24, 3 mm) and the 'w2' clip layout (the synthetic family ``hex-flange``,
``cpd_viewer/synth/worlds.py``). The steps are what a user does with their own fastener:

1. ``assets/templates/hex-flange/cad/``: the parts as a CAD tool exports them -- one file per
   part, in the CAD's own frame (Y up, the origin at the base plate's corner, millimetres): STL
   for the bolt, base plate, insulation block and rail, a binary PLY for the clip (48 segments
   around, a ring per millimetre);
2. the template, from those files only::

       cpd-viewer template --out assets/templates/hex-flange --name hex-flange \\
           --cad bolt=.../bolt.stl --cad base_plate=.../base_plate.stl ... --cad clip=.../clip.ply \\
           --frame x,-z,y

3. the check on synthetic scans of the family (3 fasteners x 7 angles x tightening and
   loosening, 640 x 512 pixels, ``synth.dataset.generate`` into a temporary folder)::

       cpd-viewer template check assets/templates/hex-flange SCANS... --manifest manifest.csv \\
           --report assets/templates/hex-flange/check --images problems
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

OUT = Path("assets") / "templates" / "hex-flange"
CAD = OUT / "cad"
T_CAD_TEMPLATE = np.array([[1.0, 0.0, 0.0, 90.0], [0.0, 0.0, 1.0, 16.0], [0.0, -1.0, 0.0, 95.0], [0, 0, 0, 1.0]])
"""The CAD frame: x along the rail, y up, z away from the rail; the origin at the base plate's
bottom corner (template (-90, 95, -16)), mm."""
FORMATS = {"clip": "ply"}
"""Mesh format per part (STL for the others)."""


def export(world_name: str) -> dict[str, Path]:
    """Write the CAD meshes (STL, the clip PLY) into ``CAD``."""
    from cpd_viewer.synth.worlds import world
    from cpd_viewer.templates.synth_cad import export_meshes

    cfg = world(world_name).fastener
    files: dict[str, Path] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for fmt in ("stl", "ply"):
            for name, f in export_meshes(cfg, Path(tmp) / fmt, T_cad_template=T_CAD_TEMPLATE, fmt=fmt).items():
                if FORMATS.get(name, "stl") == fmt:
                    dest = CAD / f.name
                    dest.parent.mkdir(parents=True, exist_ok=True)
                    os.replace(f, dest)
                    files[name] = dest
    return files


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--no-meshes", action="store_true", help="keep the shipped meshes (do not re-export them)")
    ap.add_argument("--fasteners", type=int, default=3, help="fasteners in the check (default 3)")
    ap.add_argument("--scale", type=float, default=0.5, help="scan resolution of the check (default 0.5)")
    args = ap.parse_args(argv)
    os.chdir(REPO)  # the template records the mesh files relative to the repository
    from cpd_viewer.cli import main as cli

    if args.no_meshes:
        files = {p.stem: p for p in sorted(CAD.iterdir()) if p.suffix in (".stl", ".ply")}
    else:
        files = export("hex-flange")
    cad = [
        x
        for name in ("bolt", "base_plate", "insulation_block", "rail", "clip")
        for x in ("--cad", f"{name}={files[name]}")
    ]
    code = cli(["template", "--out", str(OUT), "--name", "hex-flange", *cad, "--frame", "x,-z,y"])
    if code:
        return code
    from cpd_viewer.synth.dataset import generate
    from cpd_viewer.synth.worlds import world

    w = world("hex-flange", scale=args.scale)
    with tempfile.TemporaryDirectory() as tmp:
        generate(
            tmp,
            n_fasteners=args.fasteners,
            repeats=1,
            seed=9,
            scanner_cfg=w.scanner,
            fastener_cfg=w.fastener,
            fmt="npy",
            workers=2,
            progress=False,
        )
        scans = sorted(p.name for p in Path(tmp).glob("*.npy"))
        report = (REPO / OUT / "check").resolve()
        os.chdir(tmp)  # the report names the scans by their file name
        try:
            code = cli(
                [
                    "template",
                    "check",
                    str(REPO / OUT),
                    *scans,
                    "--manifest",
                    "manifest.csv",
                    "--report",
                    str(report),
                    "--images",
                    "problems",
                ]
            )
        finally:
            os.chdir(REPO)
    return code


if __name__ == "__main__":
    raise SystemExit(main())
