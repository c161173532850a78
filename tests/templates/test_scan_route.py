"""A template from a reference scan whose pose is not given (issue 9, section 2): found by
coarse registration against the CAD meshes, or refined from the nominal pose with regions alone;
the parts and the clip centerline measured on the scan, so every method works with it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cpd_viewer.template import load_template

from .conftest import T_CAD_TEMPLATE_METRES, cad_args, run_cli
from .test_cad import pose_error, truth_leakage


@pytest.fixture(scope="module")
def reference(tmp_path_factory, hexflange):
    """A nominal fastener of the family at 0 degrees, 4-5 mm and ~2 degrees off the nominal pose
    (the pose is not told to the command), as an organized scan file."""
    from cpd_viewer.io import write_npy
    from cpd_viewer.synth import make_fastener, scan_fastener

    s = scan_fastener(
        make_fastener(None, hexflange.fastener),
        0,
        "tighten",
        np.random.default_rng(7),
        hexflange.scanner,
        true_angle_deg=0.0,
    )
    assert np.hypot(s.truth.pose_jitter["dx_mm"], s.truth.pose_jitter["dy_mm"]) > 3.0
    path = tmp_path_factory.mktemp("ref") / "reference.npy"
    write_npy(path, s.grid)
    return path, s


@pytest.fixture(scope="module")
def from_cad(tmp_path_factory, reference, cad_dirs):
    out = tmp_path_factory.mktemp("scan-cad") / "hexf"
    T = np.linalg.inv(T_CAD_TEMPLATE_METRES)
    assert (
        run_cli(
            [
                "template",
                "--out",
                out,
                "--scan",
                reference[0],
                "--name",
                "hex-flange-scan",
                *cad_args(cad_dirs["metres"]),
                "--frame=" + ",".join(f"{v:.12g}" for v in T.ravel()),
            ]
        )
        == 0
    )
    return load_template(out)


@pytest.fixture(scope="module")
def from_like(tmp_path_factory, reference, cad_template_dir):
    """Registered against an existing template of the type (its regions kept)."""
    out = tmp_path_factory.mktemp("scan-like") / "hexf"
    assert (
        run_cli(
            ["template", "--out", out, "--scan", reference[0], "--like", cad_template_dir, "--name", "hex-flange-like"]
        )
        == 0
    )
    return load_template(out)


@pytest.fixture(scope="module")
def from_boxes(tmp_path_factory, reference, cad_template):
    """Regions written by hand (here: the CAD template's), no CAD, no pose."""
    d = tmp_path_factory.mktemp("scan-boxes")
    spec = {
        k: v
        for k, v in cad_template.to_json().items()
        if k
        in ("roi", "crop_boxes", "bolt_top_box", "midpoint_gap", "rod_radius_mm", "thread_pitch_mm", "max_angle_deg")
    }
    (d / "boxes.json").write_text(json.dumps(spec))
    assert (
        run_cli(
            [
                "template",
                "--out",
                d / "hexf",
                "--scan",
                reference[0],
                "--boxes",
                d / "boxes.json",
                "--name",
                "hex-flange-boxes",
            ]
        )
        == 0
    )
    return load_template(d / "hexf")


@pytest.mark.parametrize("which", ["from_cad", "from_like", "from_boxes"])
def test_the_reference_pose_is_found(which, request, reference):
    tpl = request.getfixturevalue(which)
    T = np.array(tpl.meta["reference_scan"]["T_scan_template"])
    mm, deg = pose_error(reference[1].truth.T_scan_template, T)
    assert mm < 0.05 and deg < 0.05, (mm, deg)
    cl = tpl.meta["reference_scan"]["centerline"]
    assert cl["from"] == "measured on the reference scan" and 570 < cl["length_mm"] < 610


@pytest.mark.parametrize("which", ["from_cad", "from_boxes"])
def test_every_stage_and_every_method_work_with_a_scan_built_template(which, request, hexflange_scans, cad_template):
    from cpd_viewer.featuresets import FEATURE_SET_INFOS, feature_vector
    from cpd_viewer.pipeline import run_pipeline
    from cpd_viewer.templates.tube import distance_to_polyline

    tpl = request.getfixturevalue(which)
    # the measured centerline follows the CAD's (the reference fastener is a nominal one)
    d = distance_to_polyline(tpl.parts["rod_centerline"], cad_template.parts["rod_centerline"])
    assert np.median(d) < 0.1 and np.percentile(d, 90) < 1.0
    for s in hexflange_scans:
        res = run_pipeline(s.scan, tpl)
        where = (which, s.truth.fastener_id, s.truth.angle_deg)
        assert set(res.stage_status().values()) == {"pass"}, (where, res.stage_status(), res.error)
        mm, deg = pose_error(s.truth.T_scan_template, res.registration.T_scan_template)
        assert mm < 0.1 and deg < 0.1, (where, mm, deg)
        assert truth_leakage(s, res) == 0, where
        for name in FEATURE_SET_INFOS:
            v = feature_vector(name, res, tpl)
            assert np.isfinite(v).all() and len(v), (where, name)


def test_a_scan_needs_a_reference_or_regions(tmp_path, reference, capsys):
    assert run_cli(["template", "--out", tmp_path / "t", "--scan", reference[0]]) == 1
    assert "--cad" in capsys.readouterr().err
    assert not (tmp_path / "t").exists()
