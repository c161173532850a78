"""Shared inputs of the template-building tests: a second fastener type (hex head with a 30 degree
chamfer, integrated flange, the w2 clip layout) as CAD mesh files, written once per session in
foreign frames and units, and the template built from those files alone by the command."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from cpd_viewer.synth.worlds import world
from cpd_viewer.types import make_transform, rotation_about

WORLD = "hex-flange"
SCALE = 0.5
"""Scans at 640 x 512 pixels."""

T_CAD_TEMPLATE_METRES = make_transform(
    rotation_about([1.0, 2.0, 0.5], math.radians(37.0)) @ rotation_about([0, 0, 1], math.radians(-120.0)),
    [1250.0, -340.0, 85.0],
)
"""An arbitrary CAD frame: rotated about a skew axis, offset by a metre (mm; the files are in metres)."""

T_CAD_TEMPLATE_YUP = make_transform(np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]]), [40.0, 20.0, -15.0])
"""A Y-up CAD frame (CAD x = template x, CAD y = template z, CAD z = -template y), origin off the
bolt axis: the axis mapping 'x,-z,y' takes it back; the files are in inches."""


def run_cli(argv: list[str]) -> int:
    from cpd_viewer.cli import main

    return main([str(a) for a in argv])


@pytest.fixture(scope="session")
def hexflange():
    return world(WORLD, scale=SCALE)


@pytest.fixture(scope="session")
def cad_dirs(tmp_path_factory, hexflange):
    """Mesh files of the hex-flange family: 'metres' (STL, skew frame) and 'inches' (OBJ, Y-up)."""
    from cpd_viewer.templates.synth_cad import export_meshes

    root = tmp_path_factory.mktemp("cad")
    a = export_meshes(hexflange.fastener, root / "metres", T_cad_template=T_CAD_TEMPLATE_METRES, units="m", fmt="stl")
    b = export_meshes(hexflange.fastener, root / "inches", T_cad_template=T_CAD_TEMPLATE_YUP, units="in", fmt="obj")
    return {"metres": a, "inches": b}


def cad_args(files: dict[str, Path]) -> list[str]:
    return [x for n, f in files.items() for x in ("--cad", f"{n}={f}")]


@pytest.fixture(scope="session")
def cad_template_dir(tmp_path_factory, cad_dirs):
    """The template the command builds from the metre files (frame: the 4 x 4 as 16 numbers)."""
    out = tmp_path_factory.mktemp("tpl") / "hexf"
    T = np.linalg.inv(T_CAD_TEMPLATE_METRES)
    assert (
        run_cli(
            [
                "template",
                "--out",
                out,
                "--name",
                "hex-flange",
                *cad_args(cad_dirs["metres"]),
                "--frame=" + ",".join(f"{v:.12g}" for v in T.ravel()),
            ]
        )
        == 0
    )
    return out


@pytest.fixture(scope="session")
def cad_template(cad_template_dir):
    from cpd_viewer.template import load_template

    return load_template(cad_template_dir)


@pytest.fixture(scope="session")
def hexflange_scans(hexflange):
    """Two fasteners of the family (their own variation, pose jitter) at 0, 135 and 270 degrees."""
    from cpd_viewer.synth import make_fastener, scan_fastener
    from cpd_viewer.synth.scanner import fastener_rng

    out = []
    for fid in (0, 1):
        fa = make_fastener(fastener_rng(99, fid), hexflange.fastener, fastener_id=fid)
        for k, a in enumerate((0, 135, 270)):
            out.append(
                scan_fastener(
                    fa, a, "tighten" if k % 2 else "loosen", np.random.default_rng(50 + 10 * fid + k), hexflange.scanner
                )
            )
    return out
