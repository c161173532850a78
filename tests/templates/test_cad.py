"""A template for a second fastener type from CAD meshes alone (issue 9, section 1).

The hex-flange family (hex head with a 30 degree chamfer, integrated flange, the w2 clip) is
written as mesh files in foreign frames and units (``conftest``); the command builds the
template from the files; our scanner then scans fasteners of the family and every stage passes,
registration is within 0.1 mm / 0.1 degree of the true pose and no part point reaches the rod.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from cpd_viewer.core.regions import Box, Cylinder, HalfSpace
from cpd_viewer.synth import PART_ID
from cpd_viewer.types import invert_transform

from .conftest import cad_args, run_cli

ROD = (PART_ID["rod"], PART_ID["rod_end"])


def pose_error(T_true, T) -> tuple[float, float]:
    d = invert_transform(T_true) @ T
    return float(np.linalg.norm(d[:3, 3])), float(np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1))))


def truth_leakage(s, res) -> int:
    """Non-clip points (by the renderer's labels) among the full-resolution rod points; flying
    pixels and outliers (the preprocess stage's business) not counted."""
    idx = res.crop.rod_index
    lab = s.truth.point_labels(s.scan)[idx]
    good = ~s.truth.point_outliers(s.scan)[idx]
    return int((good & ~np.isin(lab, ROD)).sum())


def test_the_template_has_the_parts_regions_and_centerline_of_the_type(cad_template, hexflange):
    from cpd_viewer.synth.scanner import make_fastener
    from cpd_viewer.templates.tube import distance_to_polyline

    t = cad_template
    assert t.name == "hex-flange" and t.axis_part == "bolt" and t.plane_part == "base_plate"
    assert set(t.parts) == {"bolt", "base_plate", "insulation_block", "rod_centerline"}
    regions = {r.name: r for r in t.crop_boxes}
    assert set(regions) == {"bolt", "base_plate", "insulation_block", "rail_foot"}
    # the bolt + flange: one cylinder about the axis (flange radius 24 + 1.4 mm), not 16 boxes
    bolt = regions["bolt"]
    assert isinstance(bolt, Cylinder) and np.allclose(bolt.center[:2], 0, atol=1e-6)
    assert bolt.radius == pytest.approx(25.4, abs=0.01)
    # the rail foot's 1:4 top: one plane, not 23 stair steps
    foot = regions["rail_foot"]
    assert isinstance(foot, HalfSpace)
    assert -foot.normal[1] / foot.normal[2] == pytest.approx(0.25, abs=1e-3) and abs(foot.normal[0]) < 1e-6
    assert isinstance(regions["insulation_block"], Box)
    # the plane stage's region: inside the flat top within the chamfer (0.95 x the 18 mm apothem)
    assert isinstance(t.bolt_top_box, Cylinder) and t.bolt_top_box.radius == pytest.approx(0.7 * 17.1, abs=0.1)
    # clip: the bar radius and the nominal centerline from the clip mesh's tube fit
    st = make_fastener(None, hexflange.fastener).state(0.0)
    assert t.rod_radius_mm == pytest.approx(st.rod_radius_mm, abs=0.02)
    assert distance_to_polyline(t.parts["rod_centerline"], st.centerline).max() < 0.1
    # visible surfaces only: the bolt's points are its top faces (head, chamfer, flange), no walls
    bolt_pts = t.parts["bolt"]
    assert bolt_pts[:, 2].max() == pytest.approx(56.0, abs=0.05) and bolt_pts[:, 2].min() > 40.9
    assert np.allclose(t.parts["insulation_block"][:, 2], 20.0, atol=0.05)
    meta = json.loads((t.path / "template.json").read_text())["meta"]
    assert meta["cad"]["frame"] == "4x4 T_template_cad" and meta["source"] == "CAD meshes"
    assert {u["units"] for u in meta["cad"]["units"].values()} == {"m"}  # detected from the extent


def test_other_frames_and_units_give_the_same_template(tmp_path, cad_dirs, cad_template):
    """Y-up OBJ files in inches with an axis mapping (origin found from the parts), and the metre
    files with their origin found rather than taken from the matrix: the same template."""
    from cpd_viewer.template import load_template

    out = tmp_path / "inches"
    assert (
        run_cli(
            [
                "template",
                "--out",
                out,
                "--name",
                "hex-flange",
                *cad_args(cad_dirs["inches"]),
                "--frame",
                "x,-z,y",
                "--cad-units",
                "in",
            ]
        )
        == 0
    )
    other = load_template(out)
    meta = json.loads((out / "template.json").read_text())["meta"]["cad"]
    assert meta["origin"]["mode"].startswith("auto") and meta["frame"] == "axis mapping x,-z,y"
    for name in ("bolt", "base_plate", "insulation_block"):
        d, _ = cKDTree(cad_template.parts[name]).query(other.parts[name])
        assert np.median(d) < 0.01 and len(other.parts[name]) == pytest.approx(len(cad_template.parts[name]), rel=0.01)
    for a, b in zip(cad_template.crop_boxes, other.crop_boxes, strict=True):
        assert a.name == b.name and np.allclose(a.min, b.min, atol=0.01) and np.allclose(a.max, b.max, atol=0.01)
    assert np.allclose(other.roi.min, cad_template.roi.min, atol=0.01)
    assert other.rod_radius_mm == pytest.approx(cad_template.rod_radius_mm, abs=0.01)


def test_template_points_are_what_the_camera_sees(cad_template, hexflange):
    """On a noise-free scan of the nominal fastener at the nominal pose every template point has
    a scan point next to it; raw CAD surface samples (walls, hidden faces) mostly do not."""
    from cpd_viewer.synth import ScannerConfig, make_fastener, scan_fastener
    from cpd_viewer.templates.meshes import surface_samples

    fa = make_fastener(None, hexflange.fastener)
    s = scan_fastener(
        fa,
        0,
        "tighten",
        np.random.default_rng(0),
        ScannerConfig.ideal(0.5),
        true_angle_deg=0.0,
        T_scan_template=cad_template.nominal_T_scan_template,
    )
    p_t = (s.scan.points - cad_template.nominal_T_scan_template[:3, 3]) @ cad_template.nominal_T_scan_template[:3, :3]
    tree = cKDTree(p_t)
    for name in ("base_plate", "insulation_block"):
        d, _ = tree.query(cad_template.parts[name])
        assert (d < 1.0).mean() > 0.99, name
    st = fa.state(0.0)
    raw = np.concatenate(
        [surface_samples(m, 1.0)[0] for n in ("base_plate", "insulation_block", "bolt") for m in st.meshes[n]]
    )
    raw = raw[cad_template.roi.contains(raw)]
    d, _ = tree.query(raw)
    assert (d < 1.0).mean() < 0.6


def test_every_stage_passes_on_scans_of_the_type(cad_template, hexflange_scans):
    from cpd_viewer.pipeline import run_pipeline

    for s in hexflange_scans:
        res = run_pipeline(s.scan, cad_template)
        where = (s.truth.fastener_id, s.truth.angle_deg)
        assert set(res.stage_status().values()) == {"pass"}, (
            where,
            res.stage_status(),
            res.error,
            [d.messages for d in res.diagnostics()],
        )
        mm, deg = pose_error(s.truth.T_scan_template, res.registration.T_scan_template)
        assert mm < 0.1 and deg < 0.1, (where, mm, deg)
        assert truth_leakage(s, res) == 0, where
        assert res.checks.leaked_points == 0, where
        assert res.registration.fitness > 0.99
