"""``cpd-viewer template check`` (issue 9, section 4): per-scan verdicts with reasons, the
report and crop images; a template that lets 1 % of the insulation block into the rod set fails."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from cpd_viewer.core.regions import Box
from cpd_viewer.synth import PART_ID
from cpd_viewer.templates.check import check_scan, check_scans
from cpd_viewer.types import invert_transform, transform_points

from .conftest import run_cli


@pytest.fixture(scope="module")
def scan_files(tmp_path_factory, hexflange_scans):
    """Three of the scans as organized .npy files, and a manifest with their true poses."""
    from cpd_viewer.io import write_npy

    d = tmp_path_factory.mktemp("scans")
    rows = ["scan," + ",".join(f"T{i}{j}" for i in range(4) for j in range(4))]
    files = []
    for k, s in enumerate(hexflange_scans[:3]):
        f = d / f"s{k}.npy"
        write_npy(f, s.grid)
        files.append(f)
        rows.append(f.name + "," + ",".join(f"{v:.9f}" for v in s.truth.T_scan_template.ravel()))
    (d / "manifest.csv").write_text("\n".join(rows) + "\n")
    return files, d / "manifest.csv"


def leaky(template, scan):
    """The template with its insulation-block region cut short in +x so that 1 % of the block's
    scanned points (by the renderer's labels, at the true pose) fall outside it."""
    blk = next(r for r in template.crop_boxes if r.name == "insulation_block")
    p_t = transform_points(invert_transform(scan.truth.T_scan_template), scan.scan.points)
    lab = scan.truth.point_labels(scan.scan)
    mine = (lab == PART_ID["insulation_block"]) & blk.contains(p_t) & ~scan.truth.point_outliers(scan.scan)
    x_cut = float(np.quantile(p_t[mine, 0], 0.99))
    short = Box("insulation_block", blk.min, np.array([x_cut, blk.max[1], blk.max[2]]))
    return replace(
        template, crop_boxes=tuple(short if r.name == "insulation_block" else r for r in template.crop_boxes)
    )


def test_a_good_template_passes_with_the_numbers(cad_template, hexflange_scans):
    s = hexflange_scans[0]
    c = check_scan(cad_template, s.scan, name="s0", T_true=s.truth.T_scan_template)
    assert c.status == "pass" and c.reasons == ()
    m = c.metrics
    assert m["registration"]["fitness"] > 0.99 and m["registration"]["rmse_mm"] < 0.5
    assert m["registration"]["error_vs_truth"]["mm"] < 0.1
    assert set(m["regions"]["removed"]) == {"bolt", "base_plate", "insulation_block", "rail_foot"}
    assert all(v > 1000 for v in m["regions"]["removed"].values())
    assert m["rod"]["points_full"] > 10_000 and m["leakage"]["points_full"] <= 2 and m["rod"]["off_clip"] == 0
    assert m["coverage"]["fraction"] > 0.8 and m["plane"]["inliers"] > 500
    assert len(c.view.rod) == m["rod"]["points_full"]


def test_one_percent_of_the_block_in_the_rod_set_fails(cad_template, hexflange_scans):
    from cpd_viewer.pipeline import run_pipeline

    s = hexflange_scans[0]
    bad = leaky(cad_template, s)
    c = check_scan(bad, s.scan, name="s0")
    assert c.status == "fail"
    assert any("insulation_block" in r and "rod set" in r for r in c.reasons), c.reasons
    assert c.metrics["leakage"]["fraction_of_part"]["insulation_block"] > 0.002
    # the pipeline's own checks let it through: the check is what catches it
    assert run_pipeline(s.scan, bad).ok


def test_a_missing_region_fails(cad_template, hexflange_scans):
    far = Box("rail_foot", np.array([500.0, 500.0, 500.0]), np.array([501.0, 501.0, 501.0]))
    tpl = replace(cad_template, crop_boxes=tuple(far if r.name == "rail_foot" else r for r in cad_template.crop_boxes))
    rep = check_scans(tpl, [("s0", hexflange_scans[0].scan, None)], keep_view=False)
    reasons = rep.scans[0].reasons
    assert rep.status == "fail"  # the rail foot is now in the rod set: far off the clip
    assert any(r.startswith("rod: ") and "off the clip" in r for r in reasons), reasons
    assert any("rail_foot removed no points" in r for r in reasons)


def test_the_command_writes_the_report_and_images(tmp_path, cad_template_dir, scan_files, capsys):
    import matplotlib.image as mpimg

    files, manifest = scan_files
    bad = tmp_path / "broken.ply"
    bad.write_text("ply\nformat ascii 1.0\nelement vertex 5\nend_header\n1 2\n")
    out = tmp_path / "report"
    code = run_cli(["template", "check", cad_template_dir, *files, bad, "--report", out, "--manifest", manifest])
    assert code == 3  # the unreadable file fails
    text = capsys.readouterr().out
    assert text.count("PASS") == 3 and "FAIL" in text and "broken.ply" in text
    rep = json.loads((out / "report.json").read_text())
    assert rep["format"] == "cpd_viewer.template_check/1" and rep["status"] == "fail"
    assert rep["counts"] == {"pass": 3, "warn": 0, "fail": 1}
    for entry in rep["scans"][:3]:
        assert entry["status"] == "pass" and entry["registration"]["error_vs_truth"]["deg"] < 0.1
        img = mpimg.imread(out / entry["image"])
        assert img.shape[0] > 400 and img.shape[1] > 800
    assert rep["scans"][3]["reasons"][0].startswith("load: ")
    md = (out / "report.md").read_text()
    assert "| s0.npy | pass |" in md and "![crops](crops/s0.png)" in md
    assert run_cli(["template", "check", cad_template_dir, *files]) == 0
