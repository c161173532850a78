"""``cpd-viewer template``: a template from the synthetic WJ-8 or from a reference scan, and
one-line errors on a bad boxes file (nothing written)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from cpd_viewer.errors import TemplateError
from cpd_viewer.synth import ScannerConfig, make_fastener, scan_fastener
from cpd_viewer.template import load_template

REPO = Path(__file__).resolve().parents[2]
BOXES = REPO / "scripts" / "wj8_boxes.json"


@pytest.fixture(scope="module")
def template():
    return load_template()


def _run_template(argv: list[str]) -> int:
    from cpd_viewer.cli import main

    return main(["template", *argv])


def test_template_command_from_synth(tmp_path, capsys):
    out = tmp_path / "tpl"
    args = ["--out", str(out), "--mesh-from-synth", "--boxes", str(BOXES), "--name", "X", "--scale", "0.5"]
    assert _run_template(args) == 0
    tpl = load_template(out)
    assert tpl.name == "X" and len(tpl.crop_boxes) == len(json.loads(BOXES.read_text())["crop_boxes"])
    assert all(len(tpl.parts[n]) > 1000 for n in tpl.registration_parts)
    assert "wrote template" in capsys.readouterr().out


def test_template_command_from_a_reference_scan(tmp_path, template):
    from cpd_viewer.io import write_ply

    fa = make_fastener(None)
    s = scan_fastener(fa, 0, "tighten", np.random.default_rng(0), ScannerConfig.ideal(0.5))
    ref = tmp_path / "ref.ply"
    write_ply(ref, s.scan.points, dtype=np.float64)
    out = tmp_path / "tpl"
    T = s.truth.T_scan_template.ravel().tolist()
    assert (
        _run_template(["--out", str(out), "--scan", str(ref), "--boxes", str(BOXES), "--T-scan-template", *map(str, T)])
        == 0
    )
    tpl = load_template(out)
    # crop boxes named like the parts pick them out of the scan
    assert tpl.parts["bolt"][:, 2].min() > 32 and tpl.parts["base_plate"][:, 2].max() < 2.5
    d, _ = cKDTree(template.parts["bolt"]).query(tpl.parts["bolt"])
    assert np.median(d) < 0.5


def test_template_command_errors(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text('{"roi": {"min": [0, 0, 0], "max": [1, 1, 1]}}')
    assert _run_template(["--out", str(tmp_path / "t"), "--mesh-from-synth", "--boxes", str(bad)]) == 1
    assert "missing 'crop_boxes'" in capsys.readouterr().err
    bad.write_text("{not json")
    assert _run_template(["--out", str(tmp_path / "t"), "--mesh-from-synth", "--boxes", str(bad)]) == 1
    assert "not valid JSON" in capsys.readouterr().err
    spec = json.loads(BOXES.read_text())
    spec["roi"] = {"min": [1, 0, 0], "max": [0, 1, 1]}
    bad.write_text(json.dumps(spec))
    assert _run_template(["--out", str(tmp_path / "t"), "--mesh-from-synth", "--boxes", str(bad)]) == 1
    assert "min" in capsys.readouterr().err
    with pytest.raises(TemplateError):
        load_template(tmp_path / "t")
