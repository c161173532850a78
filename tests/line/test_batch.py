"""The batch on a dask LocalCluster: equal to the single-process pipeline, failures by stage,
change alerts between inspections, kill -9 then resume."""

from __future__ import annotations

import csv
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from .conftest import manifest_rows

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def batched(model_workspace, line_dir, tmp_path_factory):
    """Both inspections of the line (plus one listed scan whose file is missing) batched on a
    LocalCluster of 2 workers: (workspace dir, {inspection: report})."""
    from cpd_viewer.line.batch import run_batch
    from cpd_viewer.line.items import read_items
    from cpd_viewer.workspace import Workspace

    root = tmp_path_factory.mktemp("batched") / "ws"
    shutil.copytree(model_workspace, root)
    m2 = root.parent / "inspection-2.csv"  # the second manifest plus a row whose file is gone
    rows = manifest_rows(line_dir, 2)
    extra = dict(rows[0], scan="gone.ply", sleeper="99", km="12.0594", fastener_id="L1-1-gone")
    with open(m2, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows([{**r, "scan": str(line_dir / "inspection-2" / r["scan"])} for r in rows] + [extra])
    ws = Workspace.open(root)
    reports = {}
    try:
        for iid, m in (("inspection-1", line_dir / "inspection-1" / "manifest.csv"), ("inspection-2", m2)):
            reports[iid] = run_batch(ws, read_items([m]), workers=2)
    finally:
        ws.close()
    return root, reports


def test_batch_equals_the_single_process_pipeline_value_for_value(batched):
    from cpd_viewer.io import load_scan
    from cpd_viewer.pipeline import run_pipeline
    from cpd_viewer.workspace import Workspace, feature_set_outcome

    root, reports = batched
    ws = Workspace.open(root)
    try:
        rep = reports["inspection-1"]
        assert rep.workers == 2 and rep.threads == 2 and rep.total == rep.done == 12 and rep.computed == 12
        model = ws.load_model()
        tpl, cfg = ws.template, ws.cfg
        n_ok = 0
        for row in rep.rows:
            res = run_pipeline(load_scan(row.item.path), tpl, cfg)  # the same scan, in this process
            cpd = feature_set_outcome(res, tpl, "cpd")
            gap = feature_set_outcome(res, tpl, "gap-plus")
            cached_cpd = ws.cache.get(row.sha256, ws.config_hash)
            cached_gap = ws.cache.get(row.sha256, ws.feature_key)
            assert cached_cpd.ok == cpd.ok and cached_gap.ok == gap.ok
            if not gap.ok:
                assert row.failed_stage == gap.stage == cached_gap.failed_stage and row.estimate.ok is False
                assert ws.store.scan_estimates(rep.model_version, ws.feature_key)[row.scan_id].failed_stage == gap.stage
                continue
            n_ok += 1
            assert np.array_equal(cached_cpd.features, np.float32(cpd.vector))
            assert np.array_equal(cached_gap.features, np.float32(gap.vector))
            mean, std = model.predict_with_uncertainty(np.float32(gap.vector).astype(np.float64)[None])
            est = ws.store.scan_estimates(rep.model_version, ws.feature_key)[row.scan_id]
            assert est.ok and est.model_version == rep.model_version
            np.testing.assert_allclose([est.angle_deg, est.std_deg], [mean[0], std[0]], rtol=0, atol=1e-9)
            pred = ws.store.get_prediction(row.scan_id, rep.model_version)  # the app's predictions too
            assert (pred.angle_deg, pred.std_deg) == (est.angle_deg, est.std_deg)
        assert n_ok >= 10
    finally:
        ws.close()


def test_failures_are_reported_by_stage_never_skipped(batched, line_dir):
    from cpd_viewer.line.export import COLUMN_NAMES
    from cpd_viewer.pipeline import STAGES
    from cpd_viewer.workspace import Workspace

    root, reports = batched
    truth = {
        1: {r["fastener_id"]: r["failure"] for r in manifest_rows(line_dir, 1)},
        2: {r["fastener_id"]: r["failure"] for r in manifest_rows(line_dir, 2)},
    }
    for i, rep in ((1, reports["inspection-1"]), (2, reports["inspection-2"])):
        by_key = {r.item.fastener_key: r for r in rep.rows}
        assert len(by_key) == rep.total  # every listed scan has a row
        for key, failure in truth[i].items():
            row = by_key[key]
            if failure == "truncated":
                assert row.failed_stage == "load" and "truncated" in row.message
            elif failure == "missing-clip":  # the pipeline cannot find the clip: a stage names it
                assert row.failed_stage in STAGES and row.estimate is not None and not row.estimate.ok
            else:
                assert row.failed_stage is None and row.ok
        assert rep.failed == sum(rep.failed_stages.values()) == sum(1 for f in truth[i].values() if f) + (i == 2)
    gone = next(r for r in reports["inspection-2"].rows if r.item.fastener_key == "L1-1-gone")
    assert gone.failed_stage == "load" and gone.sha256 is None and "gone.ply" in gone.message
    # the exported tables list the failures with their stage
    import pyarrow.parquet as pq

    from cpd_viewer.line.export import batch_records, write_tables

    csv_path, pq_path = write_tables(
        root.parent / "export" / "inspection-2", batch_records(reports["inspection-2"].rows)
    )
    with open(csv_path, newline="") as f:
        table = list(csv.DictReader(f))
    assert list(table[0]) == list(COLUMN_NAMES) and len(table) == 13
    assert {r["fastener"]: r["failed_stage"] for r in table if r["status"] == "failed"} == {
        r.item.fastener_key: r.failed_stage for r in reports["inspection-2"].rows if r.failed_stage
    }
    pt = pq.read_table(pq_path)
    assert pt.num_rows == 13 and pt.column_names == list(COLUMN_NAMES)
    assert pt.column("failed_stage").to_pylist() == [r["failed_stage"] or None for r in table]
    ws = Workspace.open(root)
    try:
        rows = ws.store.inspection_rows("inspection-2")
        assert len(rows) == 12  # the missing file has no content, hence no scan in the store
        failed = {r.fastener.key: r.estimate.failed_stage for r in rows if not r.estimate.ok}
        assert set(failed) == {k for k, f in truth[2].items() if f}
    finally:
        ws.close()


def test_second_inspection_gives_the_expected_change_alerts(batched, line_dir):
    from cpd_viewer.line.status import fastener_statuses
    from cpd_viewer.workspace import Workspace

    root, _ = batched
    first = {r["fastener_id"]: r for r in manifest_rows(line_dir, 1)}
    second = {r["fastener_id"]: r for r in manifest_rows(line_dir, 2)}
    ws = Workspace.open(root)
    try:
        st = {s.row.fastener.key: s for s in fastener_statuses(ws.store, "inspection-2")}
    finally:
        ws.close()
    both_ok = [k for k in second if not first[k]["failure"] and not second[k]["failure"]]
    assert len(both_ok) >= 9
    for k in both_ok:
        drop = int(second[k]["loosened_states"])
        s = st[k]
        assert s.state == int(second[k]["true_state"]), k  # estimates land in their state
        assert s.previous_state == int(first[k]["true_state"]) and s.change_states == -drop
        assert ("loosened" in s.alerts) == (drop > 1) and ("turned-back" in s.alerts) == (drop == 1), (k, s.alerts)
        assert s.loose == (int(second[k]["true_state"]) < 7)
    assert any("loosened" in st[k].alerts for k in both_ok) and any("turned-back" in st[k].alerts for k in both_ok)
    for k in second:
        if second[k]["failure"]:
            assert st[k].failed and "failed" in st[k].alerts and st[k].action == "inspect"


def _count(db: Path, key: str) -> int:
    if not db.exists():
        return 0
    try:
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=1)
        try:
            return con.execute("SELECT count(*) FROM entries WHERE config_hash = ?", (key,)).fetchone()[0]
        finally:
            con.close()
    except sqlite3.Error:
        return 0


@pytest.mark.slow
def test_kill_9_mid_batch_then_resume_computes_only_the_rest_and_loses_nothing(ws_dir, line_dir):
    from cpd_viewer.line.batch import run_batch
    from cpd_viewer.line.items import read_items
    from cpd_viewer.store import FeatureCache
    from cpd_viewer.workspace import Workspace

    manifests = [line_dir / "inspection-1" / "manifest.csv", line_dir / "inspection-2" / "manifest.csv"]
    ws = Workspace.open(ws_dir)
    fk, h = ws.feature_key, ws.config_hash
    ws.close()
    db = ws_dir / "features" / "features.sqlite"
    before = _count(db, fk)
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "cpd_viewer",
            "batch",
            str(ws_dir),
            *map(str, manifests),
            "--workers",
            "2",
            "--no-progress",
            "--no-export",
        ],
        env=env,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 600
        while _count(db, fk) < before + 3 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert proc.poll() is None, f"the batch ended before it could be killed: {proc.stderr.read().decode()[-500:]}"
        os.killpg(proc.pid, signal.SIGKILL)  # the parent, its scheduler and the workers: mid-batch
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == -signal.SIGKILL
    cache = FeatureCache(ws_dir / "features")
    try:
        idx = {row[0]: row[5] for row in cache.index(fk)}
    finally:
        cache.close()
    n_before = len(idx) - before
    assert 3 <= n_before < 24  # killed mid-batch
    ws = Workspace.open(ws_dir)
    try:
        rep = run_batch(ws, read_items(manifests), workers=2)
        assert rep.computed == 24 - n_before and rep.cached == n_before  # only the rest was computed
        assert rep.done == 24
        after = {row[0]: row[5] for row in ws.cache.index(fk)}
        assert {s: after[s] for s in idx} == idx  # nothing computed before the kill was computed again
        assert len(after) - before == 24 and len(ws.cache.index(h)) >= 24
        for iid in ("inspection-1", "inspection-2"):
            rows = ws.store.inspection_rows(iid)
            assert len(rows) == 12 and all(r.estimate is not None for r in rows)  # nothing lost
        assert ws.store.get_inspection("inspection-2").batch_at is not None
    finally:
        ws.close()


@pytest.mark.slow
def test_relative_estimates_beside_the_absolute_with_references_from_the_first_inspection(ws_dir, line_dir):
    """A rel-gap model (trained on the demo fasteners' references) beside the gap-plus one: the
    first inspection's reference rows become the line fasteners' references; the second
    inspection's scans get a relative estimate beside the absolute one."""
    from cpd_viewer.line.batch import run_batch
    from cpd_viewer.line.items import read_items
    from cpd_viewer.line.status import fastener_statuses
    from cpd_viewer.workspace import TrainingSettings, Workspace

    ws = Workspace.open(ws_dir)
    try:
        gap_version = ws.active_model().version
        for row in ws.store.list_scans("labelled"):  # each demo fastener's fully tight scan (as installed)
            if row.label.angle_deg == 270 and row.label.direction == "tighten":
                ws.set_reference(row.scan.id, annotator="test")
        ws.set_model_features("rel-gap")
        ws.retrain(settings=TrainingSettings(n_members=2, cv_folds=2, max_iter=60))
        rel_version = ws.active_model().version
        assert rel_version != gap_version
        reps = [run_batch(ws, read_items([line_dir / f"inspection-{i}" / "manifest.csv"]), workers=2) for i in (1, 2)]
        assert f"absolute v{gap_version}" in reps[0].models and f"relative v{rel_version} (rel-gap)" in reps[0].models
        second = {r["fastener_id"]: r for r in manifest_rows(line_dir, 2)}
        first = {r["fastener_id"]: r for r in manifest_rows(line_dir, 1)}
        refs = ws.store.references()
        for k, r in first.items():  # the references the manifest named, with their known angles
            assert (k in refs) == (r["reference"] == "1")
            if k in refs:
                assert refs[k].angle_deg == float(r["reference_angle_deg"])
        rows = {r.fastener.key: r for r in ws.store.inspection_rows("inspection-2")}
        n_rel = 0
        for k, row in rows.items():
            e = row.estimate
            if not e.ok:
                continue
            assert e.angle_deg is not None  # the absolute estimate is always there
            if k in refs:
                n_rel += 1
                assert e.reference_scan_id == refs[k].scan_id and e.relative_method == f"rel-gap v{rel_version}"
                assert abs(e.relative_angle_deg - float(second[k]["true_angle_deg"])) < 22.5
            else:
                assert e.relative_angle_deg is None
            pred = ws.store.get_prediction(row.scan_id, rel_version)  # the app shows the active (relative) one
            assert (pred is None) == (e.relative_angle_deg is None)
        assert n_rel >= 9
        st = {s.row.fastener.key: s for s in fastener_statuses(ws.store, "inspection-2")}
        for k, s in st.items():
            if k in refs and rows[k].estimate.ok:  # the state shown is the relative estimate's
                assert s.state == int(second[k]["true_state"]) and s.change_states == -int(second[k]["loosened_states"])
    finally:
        ws.close()
