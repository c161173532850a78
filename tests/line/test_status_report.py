"""Per-fastener status and alerts (known answers), the maintenance report and its commands."""

from __future__ import annotations

import csv
import re
import shutil

import pytest

from cpd_viewer.line.status import Thresholds, status_of
from cpd_viewer.store import InspectionRow, LineFastener, LinePosition, ScanEstimate


def _row(angle: float | None, *, std: float = 2.0, failed: str | None = None, flags=()) -> InspectionRow:
    est = None
    if failed is not None:
        est = ScanEstimate(1, 1, "k", False, failed, "why")
    elif angle is not None:
        est = ScanEstimate(1, 1, "k", True, angle_deg=angle, std_deg=std, flags=tuple(flags))
    f = LineFastener(1, "f", LinePosition(km=1.0), None, "")
    return InspectionRow("i", f, 1, "s.ply", "0" * 64, None, est)


@pytest.mark.parametrize(
    "before, now, alerts, change, action",
    [
        (270, 268, (), 0, None),  # tight, unchanged
        (270, 225, ("turned-back",), -1, "re-tighten"),  # one state back
        (270, 180, ("loosened",), -2, "re-tighten"),  # more than one state
        (270, 0, ("loosened",), -6, "re-tighten"),
        (90, 270, (), 4, None),  # re-tightened since
        (None, 135, (), None, "re-tighten"),  # first seen, loose
    ],
)
def test_change_and_alerts_known_answers(before, now, alerts, change, action):
    s = status_of(_row(now), _row(before) if before is not None else None, Thresholds(), "i0")
    assert s.alerts == alerts and s.change_states == change and s.action == action
    assert s.changed == (change not in (None, 0))


def test_failed_uncertain_flagged_and_thresholds():
    th = Thresholds()
    f = status_of(_row(None, failed="crop"), _row(270), th)
    assert f.failed and f.alerts == ("failed",) and f.action == "inspect" and f.state is None
    u = status_of(_row(270, std=30.0), None, th)
    assert u.uncertain and u.action == "re-scan" and "uncertain" in u.alerts
    g = status_of(_row(270, flags=("checks: few points",)), None, th)
    assert g.flagged and g.alerts == ("flagged",) and g.action is None
    loose6 = status_of(_row(225), None, Thresholds(tight_state=6))
    assert not loose6.loose and loose6.action is None  # state 6 is tight enough at tight_state 6
    assert status_of(_row(180), _row(270), Thresholds(loosened_states=2)).alerts == ("turned-back",)
    with pytest.raises(ValueError, match="tight_state"):
        Thresholds(tight_state=8)


@pytest.mark.slow
def test_batch_and_report_commands(ws_dir, line_dir, capsys):
    from cpd_viewer.cli import main

    from .conftest import manifest_rows

    batched_ws = ws_dir
    for i in (1, 2):
        assert (
            main(
                [
                    "batch",
                    str(ws_dir),
                    str(line_dir / f"inspection-{i}" / "manifest.csv"),
                    "--workers",
                    "2",
                    "--no-progress",
                ]
            )
            == 0
        )
    out = capsys.readouterr().out
    assert "batch: 12/12 scans" in out and "failed at" in out
    for i in (1, 2):  # the exports of each inspection
        assert (batched_ws / "exports" / "batch" / f"inspection-{i}.csv").is_file()
        assert (batched_ws / "exports" / "batch" / f"inspection-{i}.parquet").is_file()
    assert main(["report", str(batched_ws), "--inspection", "inspection-2"]) == 0
    line = capsys.readouterr().out.splitlines()[0]
    assert re.match(r"report inspection-2: 12 fasteners: \d+ tight, \d+ loose, 1 failed", line), line
    rdir = batched_ws / "reports" / "inspection-2"
    with open(rdir / "maintenance.csv", newline="") as f:
        todo = list(csv.DictReader(f))
    truth = {r["fastener_id"]: r for r in manifest_rows(line_dir, 2)}
    expected = {k for k, r in truth.items() if r["failure"] or int(r["true_state"]) < 7}
    assert {r["fastener"] for r in todo} == expected  # loose, loosened and failed: the list to act on
    kms = [float(r["km"]) for r in todo]
    assert kms == sorted(kms)  # by position
    by = {r["fastener"]: r for r in todo}
    for k, r in truth.items():
        if r["failure"]:
            assert by[k]["action"] == "inspect" and by[k]["failed_stage"]
        elif k in by:
            assert by[k]["action"] == "re-tighten" and by[k]["scan"].endswith(r["scan"])
    page = (rdir / "index.html").read_text()
    assert page.count('class="mark"') == 12 and page.count("<svg") == 3
    assert 'data-failed="1"' in page and 'data-changed="1"' in page and "Maintenance list (" in page
    assert "http://" not in page.replace('xmlns="http://www.w3.org/2000/svg"', "")  # self-contained
    with open(rdir / "fasteners.csv", newline="") as f:
        assert len(list(csv.DictReader(f))) == 12


def test_report_command_errors_are_one_line(ws_dir, capsys):
    from cpd_viewer.cli import main

    assert main(["report", str(ws_dir)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: {ws_dir.resolve()}: no inspection recorded yet: run cpd-viewer batch first"]
    assert main(["batch", str(ws_dir), str(ws_dir / "nothing.csv"), "--no-progress"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: {ws_dir / 'nothing.csv'}: no such file or directory"]


def test_batch_without_a_model_refuses_before_any_work(ws_dir, line_dir, capsys):
    from cpd_viewer.cli import main
    from cpd_viewer.workspace import Workspace

    ws = Workspace.open(ws_dir)
    ws.set_model_features("cpd")  # no cpd model was trained
    ws.close()
    shutil.rmtree(ws_dir / "exports", ignore_errors=True)
    assert main(["batch", str(ws_dir), str(line_dir / "inspection-1" / "manifest.csv"), "--no-progress"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no model for feature set 'cpd'" in err[0] and "retrain" in err[0]
    assert not (ws_dir / "exports").exists()
