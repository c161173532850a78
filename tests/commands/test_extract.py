"""``cpd-viewer extract``: the pipeline on one synthetic scan, the effective config in the JSON
(and back through --config), a failed stage (exit 3), bad options (exit 1, nothing written)."""

from __future__ import annotations

import json

from cpd_viewer.cli import main
from cpd_viewer.config import PipelineConfig, config_hash, config_to_dict, override


def test_extract_writes_features_and_the_effective_config(scan_file, tmp_path, capsys):
    out = tmp_path / "out.json"
    argv = [
        "extract",
        str(scan_file),
        "--units",
        "mm",
        "--k",
        "20",
        "--p",
        "300",
        "--set",
        "plane.threshold_mm=0.2",
        "--json",
        str(out),
    ]
    assert main(argv) == 0
    expected = override(PipelineConfig(), ["normals.k=20", "features.p=300", "plane.threshold_mm=0.2"])
    printed = capsys.readouterr().out
    assert f"config    {config_hash(expected)} (k=20, p=300)" in printed
    for stage in ("preprocess", "registration", "crop", "normals", "centerline", "plane", "features"):
        assert f"  {stage:<12} pass" in printed, printed
    data = json.loads(out.read_text())
    assert data["ok"] and data["failed_stage"] is None and data["config_hash"] == config_hash(expected)
    assert data["pipeline"] == config_to_dict(expected) and len(data["features"]) == 300
    assert data["units"]["in_file"] == "mm" and data["n_points"] > 50_000
    distances = data["features"]
    assert distances == sorted(distances) and 10 < distances[len(distances) // 2] < 40  # mm above the bolt top
    # the JSON is a config file: --config reproduces the run's config
    again = tmp_path / "again.json"
    assert main(["extract", str(scan_file), "--units", "mm", "--config", str(out), "--json", str(again)]) == 0
    assert json.loads(again.read_text())["config_hash"] == config_hash(expected)
    assert json.loads(again.read_text())["features"] == distances


def test_a_failed_stage_exits_3_and_still_writes_the_json(scan_file, tmp_path, capsys):
    out = tmp_path / "out.json"
    argv = [
        "extract",
        str(scan_file),
        "--units",
        "mm",
        "--p",
        "300",
        "--set",
        "crop.min_rod_points=10000000",
        "--json",
        str(out),
    ]
    assert main(argv) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {scan_file}: crop failed: ")
    data = json.loads(out.read_text())
    assert not data["ok"] and data["failed_stage"] == "crop" and data["features"] is None
    assert data["pipeline"]["crop"]["min_rod_points"] == 10_000_000


def test_bad_options_are_one_line_and_write_nothing(scan_file, tmp_path, capsys):
    out = tmp_path / "out.json"
    bad_config = tmp_path / "bad.json"
    bad_config.write_text('{"normals": {"k": 80}}')
    cases = [
        (["--k", "65"], "error: --k normals.k=65: normals.k must be in 3..64, got 65"),
        (
            ["--set", "plane.threshold=0.2"],
            (
                "error: --set plane.threshold=0.2: plane has no field 'threshold'; "
                "known: threshold_mm, iterations, seed, min_inliers"
            ),
        ),
        (
            ["--set", "registration.method=ransac"],
            "error: --set registration.method=ransac: expected one of 'features', 'icp', got 'ransac'",
        ),
        (["--config", str(bad_config)], f"error: {bad_config}: normals.k: normals.k must be in 3..64, got 80"),
        (["--config", str(tmp_path / "none.json")], f"error: {tmp_path / 'none.json'}: cannot read"),
    ]
    for extra, line in cases:
        assert main(["extract", str(scan_file), "--json", str(out), *extra]) == 1
        captured = capsys.readouterr()
        assert captured.err.startswith(line) and len(captured.err.splitlines()) == 1, captured.err
        assert captured.out == ""
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["bad.json"]
