"""The synthetic line: the plan of states, positions, the files, the command and the demo's line."""

from __future__ import annotations

import json

import pytest

from cpd_viewer.synth.line import (
    FAILURES,
    MANIFEST_COLUMNS,
    LineSpec,
    plan,
    position_of,
    scan_name,
)

from .conftest import manifest_rows


def test_plan_is_deterministic_and_has_the_promised_mix():
    spec = LineSpec(sleepers=25)  # 100 fasteners
    p = plan(spec, seed=3)
    assert p == plan(spec, seed=3) and p != plan(spec, seed=4)
    first, second = p[1], p[2]
    n = spec.n_fasteners
    assert sum(s["angle_deg"] == 270 for s in first) == n - 10  # mostly tight: 10 % loose
    assert {s["direction"] for s in first if s["angle_deg"] < 270} == {"loosen"}
    drops = [s["loosened_states"] for s in second if s["loosened_states"]]
    assert len(drops) == 8 and 1 in drops and any(d > 1 for d in drops)
    for a, b in zip(first, second, strict=True):  # only the loosened ones changed, by their drop
        if b["loosened_states"]:
            assert a["angle_deg"] == 270 and b["angle_deg"] == 270 - 45 * b["loosened_states"] and not b["failure"]
            assert not a["failure"]
        else:
            assert b["angle_deg"] == a["angle_deg"]
    for states in (first, second):
        fails = [s["failure"] for s in states if s["failure"]]
        assert len(fails) == 4 and set(fails) <= set(FAILURES)
    assert {s["failure"] for s in first + second if s["failure"]} == set(FAILURES)


def test_positions_and_names():
    spec = LineSpec(sleepers=2, km0=100.0)
    assert position_of(spec, 5) == {
        "line": "L1",
        "track": "1",
        "km": 100.0006,
        "sleeper": 1,
        "side": "left",
        "position": "gauge",
    }
    assert scan_name(spec, 7, "pcd") == "L1_km100.000600_s0001_right_field.pcd"
    with pytest.raises(ValueError, match="sleepers"):
        LineSpec(sleepers=0)


def test_generated_line_files_and_manifests(line_dir):
    info = json.loads((line_dir / "line.json").read_text())
    assert info["spec"]["sleepers"] == 3 and set(info["inspections"]) == {"inspection-1", "inspection-2"}
    for i in (1, 2):
        rows = manifest_rows(line_dir, i)
        assert len(rows) == 12 and list(rows[0]) == list(MANIFEST_COLUMNS)
        assert {r["inspection"] for r in rows} == {f"inspection-{i}"}
        assert all((line_dir / f"inspection-{i}" / r["scan"]).is_file() for r in rows)
        assert "angle_deg" not in rows[0]  # truth, not labels
        assert [r["reference"] for r in rows] == [str(int(i == 1 and not r["failure"])) for r in rows]


def test_synth_command_writes_a_line_and_refuses_a_foreign_folder(tmp_path, capsys):
    from cpd_viewer.cli import main

    out = tmp_path / "line"
    assert main(["synth", "--out", str(out), "--line", "1", "--scale", "0.1", "--workers", "1", "--no-progress"]) == 0
    assert "wrote a line of 1 sleepers x 4 fasteners in 2 inspections" in capsys.readouterr().out
    assert len(manifest_rows(out, 2)) == 4
    assert main(["synth", "--out", str(out), "--line", "1", "--scale", "0.1", "--workers", "1", "--no-progress"]) == 1
    assert "not empty" in capsys.readouterr().err
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "keep.txt").write_text("x")
    assert main(["synth", "--out", str(tmp_path / "other"), "--line", "1", "--force", "--no-progress"]) == 1
    assert "not a synthetic line" in capsys.readouterr().err and (tmp_path / "other" / "keep.txt").exists()


@pytest.mark.slow
def test_the_demo_line_is_batched_and_reported(ws_dir):
    from cpd_viewer.commands.demo import _build_line
    from cpd_viewer.workspace import Workspace

    ws = Workspace.open(ws_dir)
    try:
        info = _build_line(ws, sleepers=1, scale=0.25, seed=1, workers=2, log=lambda m: None, progress=False)
        assert [i["id"] for i in info["inspections"]] == ["inspection-1", "inspection-2"]
        assert all(i["scans"] == 4 for i in info["inspections"])
        assert (ws.root / info["report"]).is_file()
        assert [i.id for i in ws.store.list_inspections()] == ["inspection-1", "inspection-2"]
        assert all(r.estimate is not None for r in ws.store.inspection_rows("inspection-2"))
    finally:
        ws.close()
