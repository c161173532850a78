"""``cpd-viewer init``: the pipeline options end up in the workspace's config; a bad one creates
nothing; an existing workspace is left as it is."""

from __future__ import annotations

import json

from cpd_viewer.cli import main
from cpd_viewer.config import PipelineConfig, config_from_dict, config_hash, override


def test_init_records_the_effective_config(tmp_path, capsys):
    ws = tmp_path / "ws"
    assert (
        main(
            [
                "init",
                str(ws),
                "--p",
                "200",
                "--set",
                "normals.k=20",
                "--set",
                "centerline.rod_radius_mm=6.4",
                "--features",
                "cpd",
            ]
        )
        == 0
    )
    expected = override(PipelineConfig(), ["features.p=200", "normals.k=20", "centerline.rod_radius_mm=6.4"])
    out = capsys.readouterr().out
    assert f"created workspace {ws} " in out and f"config {config_hash(expected)}" in out
    settings = json.loads((ws / "workspace.json").read_text())
    assert config_from_dict(settings["pipeline"]) == expected
    # again: kept as it is, whatever the options say now
    assert main(["init", str(ws), "--k", "8"]) == 0
    assert "already exists" in capsys.readouterr().out
    assert config_from_dict(json.loads((ws / "workspace.json").read_text())["pipeline"]) == expected


def test_a_bad_option_creates_nothing(tmp_path, capsys):
    ws = tmp_path / "ws"
    assert main(["init", str(ws), "--set", "normals.k=1"]) == 1
    assert capsys.readouterr().err.splitlines() == ["error: --set normals.k=1: normals.k must be in 3..64, got 1"]
    assert not ws.exists()
