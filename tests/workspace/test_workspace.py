"""The workspace on disk (GUI-free): init/open, imports, features via the cache, retrain, the queue."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from gui.fastener import build_workspace, make_scan, make_template

from cpd_viewer.config import PipelineConfig, config_hash, config_with
from cpd_viewer.io import write_ply
from cpd_viewer.workspace import SYNTHETIC_ANNOTATOR, Workspace, WorkspaceError

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    return build_workspace(tmp_path_factory.mktemp("ws") / "ws", fasteners=3, labelled=2)


@pytest.fixture
def tpl_dir(tmp_path) -> Path:
    make_template(tmp_path / "tpl")
    return tmp_path / "tpl"


def small_cfg():
    return config_with(PipelineConfig(), ["features.p=200"])


def test_init_creates_layout_and_reopens(tmp_path, tpl_dir):
    ws = Workspace.init(tmp_path / "w", template=tpl_dir, cfg=small_cfg())
    for sub in ("scans", "models", "features"):
        assert (ws.root / sub).is_dir()
    assert (ws.root / "cpd_viewer.sqlite").is_file()
    data = json.loads((ws.root / "workspace.json").read_text())
    assert data["format"] == "cpd_viewer.workspace/1" and data["pipeline"]["features"]["p"] == 200
    assert ws.store.get_config(ws.config_hash) is not None
    ws.close()
    again = Workspace.init(tmp_path / "w")  # existing: opened unchanged
    assert again.cfg.features.p == 200 and again.template.name == "handmade"
    again.close()


def test_open_refuses_a_non_workspace(tmp_path):
    with pytest.raises(WorkspaceError, match="not a cpd_viewer workspace"):
        Workspace.open(tmp_path)
    (tmp_path / "workspace.json").write_text("{nope")
    with pytest.raises(WorkspaceError, match="not valid JSON"):
        Workspace.open(tmp_path)


def test_import_files_folders_dedupe_and_bad_files(tmp_path, tpl_dir):
    ws = Workspace.init(tmp_path / "w", template=tpl_dir, cfg=small_cfg())
    src = tmp_path / "in"
    (src / "sub").mkdir(parents=True)
    write_ply(src / "f01_a.ply", make_scan(0, seed=1, step=2.0))
    write_ply(src / "sub" / "f02_b.ply", make_scan(90, seed=2, step=2.0))
    (src / "broken.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 100\n")
    (src / "notes.md").write_text("ignored: not a scan suffix")
    r = ws.import_paths([src])
    assert len(r.added) == 2 and len(r.errors) == 1 and "broken.ply" in r.errors[0]
    s = ws.store.get_scan(r.added[0])
    assert s.path.startswith("scans/") and (ws.root / s.path).is_file() and s.fastener_id == "f01"
    assert s.n_points > 1000
    again = ws.import_paths([src / "f01_a.ply", tmp_path / "missing.ply"])
    assert again.added == [] and again.existing == [r.added[0]] and "no such file" in again.errors[0]
    up = ws.import_upload("weird name?.ply", (src / "f01_a.ply").read_bytes())
    assert up.existing == [r.added[0]]
    ws.close()


def test_import_manifest_with_labels_and_truth(tmp_path, tpl_dir):
    ws = Workspace.init(tmp_path / "w", template=tpl_dir, cfg=small_cfg())
    src = tmp_path / "syn"
    src.mkdir()
    rows = [
        {
            "scan": f"s{i}.ply",
            "fastener_id": "7",
            "angle_deg": a,
            "state": i + 1,
            "direction": d,
            "repeat": 0,
            "true_angle_deg": a + 1.5,
            "bolt_travel_mm": 3 * a / 360,
        }
        for i, (a, d) in enumerate([(0, "tighten"), (90, "tightening"), (270, "loosen")])
    ]
    for r in rows:
        write_ply(src / r["scan"], make_scan(r["angle_deg"], seed=int(r["state"]), step=2.0))
    with open(src / "manifest.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    res = ws.import_manifest(src / "manifest.csv", label=lambda r: r["angle_deg"] != "270")
    assert len(res.added) == 3 and res.labelled == 2 and not res.errors
    labs = [ws.store.current_label(i) for i in res.added]
    assert [(lab.angle_deg, lab.direction, lab.annotator) for lab in labs[:2]] == [
        (0, "tighten", SYNTHETIC_ANNOTATOR),
        (90, "tighten", SYNTHETIC_ANNOTATOR),
    ]
    assert labs[2] is None
    meta = ws.store.get_scan(res.added[1]).meta
    assert meta["true_angle_deg"] == pytest.approx(91.5) and meta["true_direction"] == "tighten"
    assert ws.store.get_scan(res.added[0]).fastener_id == "7"
    # Re-import: nothing new, no duplicate labels.
    again = ws.import_manifest(src / "manifest.csv")
    assert again.added == [] and again.labelled == 1  # the 270 row now labelled
    bad = tmp_path / "bad.csv"
    bad.write_text("foo,bar\n1,2\n")
    with pytest.raises(WorkspaceError, match="'scan'"):
        ws.import_manifest(bad)
    ws.close()


def test_features_cache_training_and_queue(built):
    ws = Workspace.open(built)
    rep = ws.compute_features()  # everything cached by the build
    assert rep.computed == 0 and rep.cached == ws.store.counts().total
    ta = ws.training_arrays()
    assert ta.X.shape == (14, 200) and set(ta.groups) == {"f00", "f01"} and np.isfinite(ta.X).all()
    rec = ws.store.get_active_model()
    assert rec is not None and rec.metrics["cv"]["n"] == 14 and rec.metrics["cv_predictions"]["y_true"]
    assert len(ws.store.get_predictions(rec.version)) == ws.store.counts().total
    unl = ws.store.scan_ids("unlabelled")
    nxt = ws.next_useful()
    assert nxt in unl
    sug = ws.suggestion(nxt)
    assert sug is not None and sug.model_version == rec.version and sug.std_deg is not None
    assert ws.next_useful(exclude=unl) is None
    ws.close()


def test_retrain_progress_and_too_few_labels(tmp_path, built):
    import shutil

    dest = tmp_path / "copy"
    shutil.copytree(built, dest)
    ws = Workspace.open(dest)
    events = []
    res = ws.retrain(progress=events.append)
    assert res.version == 2 and res.model_path.is_file() and res.model_path.with_suffix(".json").is_file()
    assert events[-1].phase == "done" and events[-1].fraction == 1.0
    assert any(e.info is not None for e in events)
    fr = [e.fraction for e in events]
    assert fr == sorted(fr)
    assert np.isfinite(res.y_cv).all() and res.metrics["cv_folds"] == 2
    assert ws.load_model(res.version).n_features_in_ == 200
    ws.close()
    empty = Workspace.init(tmp_path / "empty", template=ws.template_dir, cfg=small_cfg())
    with pytest.raises(WorkspaceError, match="at least 2 labelled"):
        empty.retrain()
    empty.close()


def test_cold_start_queue_spreads_over_the_feature_range(tmp_path, built):
    import shutil

    dest = tmp_path / "cold"
    shutil.copytree(built, dest)
    ws = Workspace.open(dest)
    ws.store.set_active_model(None)
    for sid in ws.store.scan_ids("labelled"):
        ws.store.undo_label(sid, "t")
    summary = {i: float(np.median(ws.features_of(i))) for i in ws.store.scan_ids("all")}
    picks = []
    for _ in range(3):
        sid = ws.next_useful()
        picks.append(sid)
        ws.store.add_label(sid, 0, "tighten", "t", ws.config_hash)
    vals = [summary[i] for i in picks]
    assert len(set(picks)) == 3
    # Mid-range first, then the two ends: three labels already span the states' feature range.
    span = max(summary.values()) - min(summary.values())
    assert max(vals) - min(vals) >= 0.8 * span
    ws.close()


def test_export_labels_csv_with_features(built, tmp_path):
    ws = Workspace.open(built)
    out = tmp_path / "labels.csv"
    n = ws.export_labels_csv(out)
    with open(out, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert n == len(rows) == 14 and rows[0]["annotator"] == SYNTHETIC_ANNOTATOR and rows[0]["f199"] != ""
    assert ws.export_labels_csv_bytes().startswith(b"scan_id,")
    ws.close()


def test_set_config_changes_hash_and_refuses_old_models(built, tmp_path):
    import shutil

    dest = tmp_path / "cfg"
    shutil.copytree(built, dest)
    ws = Workspace.open(dest)
    old = ws.config_hash
    ws.set_config(config_with(ws.cfg, ["normals.k=20"]))
    assert ws.config_hash != old and Workspace.open(dest).config_hash == ws.config_hash
    from cpd_viewer.errors import ModelError

    old_version = ws.store.list_models()[-1].version
    assert ws.active_model() is None and ws.suggestion(1) is None  # no model of this config: no suggestions
    with pytest.raises(ModelError, match="pipeline config"):
        ws.load_model(old_version)
    ws.set_config(config_with(ws.cfg, ["normals.k=16"]))  # back: the old model serves again
    assert ws.config_hash == old and ws.active_model().version == old_version
    ws.set_config(config_with(ws.cfg, ["normals.k=20"]))
    assert ws.features_of(1) is None  # not computed under the new config yet
    ws.close()


def test_cli_init_and_import(tmp_path, tpl_dir):
    import importlib.util

    from cpd_viewer.cli import COMMANDS

    missing = [c for c in COMMANDS if importlib.util.find_spec(f"cpd_viewer.commands.{c}") is None]
    if missing:
        pytest.skip(f"CLI commands not written yet: {missing}")
    src = tmp_path / "in"
    src.mkdir()
    write_ply(src / "f03_x.ply", make_scan(45, seed=9, step=2.0))
    w = tmp_path / "cli_ws"
    env_py = sys.executable
    r = subprocess.run(
        [env_py, "-m", "cpd_viewer", "init", str(w), "--template", str(tpl_dir), "--p", "200", "--features", "cpd"],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert "created workspace" in r.stdout
    r = subprocess.run(
        [env_py, "-m", "cpd_viewer", "import", str(w), str(src), "--features"],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert "1 scans added" in r.stdout and "features: 1 computed" in r.stderr
    r = subprocess.run(
        [env_py, "-m", "cpd_viewer", "serve", str(tmp_path / "nope")],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )
    assert r.returncode == 1 and "not a cpd_viewer workspace" in r.stderr and "Traceback" not in r.stderr
    ws = Workspace.open(w)
    assert ws.store.counts().total == 1 and config_hash(ws.cfg) == ws.config_hash
    ws.close()


def test_workspace_imports_no_gui_or_torch():
    code = "import sys, cpd_viewer.workspace; print(sorted({'viser', 'torch'} & set(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def test_template_change_is_detected(tmp_path, tpl_dir):
    ws = Workspace.init(tmp_path / "w", template=tpl_dir, cfg=small_cfg())
    assert ws.settings.template_fingerprint and not ws.template_changed
    ws.close()
    (tpl_dir / "extra.json").write_text("{}")
    assert Workspace.open(tmp_path / "w").template_changed


def test_stage_status_has_one_writer_the_cache_sync(tmp_path, tpl_dir, monkeypatch):
    from cpd_viewer.store import LabelStore

    ws = Workspace.init(tmp_path / "w", template=tpl_dir, cfg=small_cfg(), features="cpd")
    src = tmp_path / "in"
    src.mkdir()
    write_ply(src / "f01_a.ply", make_scan(0, seed=1, step=2.0))
    rng = np.random.default_rng(0)
    write_ply(src / "f02_noise.ply", rng.uniform(-50, 50, (3000, 3)) + [0, 0, 600])  # no fastener in it
    good, bad = ws.import_paths([src]).added

    def double_write(*args, **kwargs):
        raise AssertionError("stage status written outside sync_from_cache")

    monkeypatch.setattr(LabelStore, "put_stage_statuses", double_write)
    rep = ws.compute_features(workers=1)
    assert (rep.computed, rep.failed) == (1, 1)
    assert ws.store.get_stage_status(good, ws.config_hash).ok
    failed = ws.store.get_stage_status(bad, ws.config_hash)
    assert not failed.ok and failed.failed_stage == ws.feature_failure(bad)[0]
    assert ws.store.counts(config_hash=ws.config_hash).stage_failed == 1
    assert set(ws.store.features_indexed(ws.config_hash)) == {ws.store.get_scan(good).sha256}
    # The app's live run: the same single writer, for that scan only.
    from cpd_viewer.pipeline import run_pipeline

    ws.cache.discard(ws.store.get_scan(good).sha256, ws.config_hash)
    ws.record_result(good, run_pipeline(ws.load_scan(good), ws.template, ws.cfg))
    assert ws.has_features(good) and ws.store.get_stage_status(good, ws.config_hash).ok
    ws.close()


def test_suggestions_say_when_a_scan_is_unlike_the_training_set(tmp_path, built):
    import shutil

    from cpd_viewer.workspace.neighbours import neighbours_path

    dest = tmp_path / "copy"
    shutil.copytree(built, dest)
    ws = Workspace.open(dest)
    try:
        res = ws.retrain()
        assert neighbours_path(res.model_path).is_file()  # the training set beside the weights
        labelled = [r.scan_id for r in ws.store.training_set(ws.feature_key)]
        sid = labelled[0]
        normal = ws.suggestion(sid)
        assert normal is not None and not any(f.startswith("novel") for f in normal.flags)
        x = np.asarray(ws.features_of(sid), np.float64)
        odd = ws.suggestion(sid, features=x + 5.0 * np.abs(x).max())  # nothing like it was trained on
        assert odd is not None and any(f.startswith("novel") for f in odd.flags), odd
        # the stored prediction keeps its number, and the flags are computed afresh
        assert odd.angle_deg == normal.angle_deg
        # a model without the file still suggests, without these flags
        neighbours_path(res.model_path).unlink()
        plain = ws.suggestion(sid, features=x + 5.0 * np.abs(x).max())
        assert plain is not None and not any(f.startswith(("novel", "ambiguous")) for f in plain.flags)
    finally:
        ws.close()


def test_the_retrain_records_its_error_bound_and_an_unbounded_model_flags_every_suggestion(built):
    from dataclasses import replace

    from cpd_viewer.evaluation.error_bound import worst_error_bound_deg
    from cpd_viewer.workspace.modelling import model_flags

    ws = Workspace.open(built)
    try:
        rec = ws.store.get_active_model()
        cv = rec.metrics["cv_predictions"]
        y, y_cv = np.array(cv["y_true"]), np.array([np.nan if v is None else v for v in cv["y_cv"]], float)
        ok = np.isfinite(y_cv)
        want = worst_error_bound_deg(np.abs(y_cv - y)[ok], np.array(cv["group"])[ok])
        assert rec.metrics["error_bound_deg"] == pytest.approx(want)
        assert model_flags(replace(rec, metrics={**rec.metrics, "error_bound_deg": 60.0})) == ()
        (msg,) = model_flags(replace(rec, metrics={**rec.metrics, "error_bound_deg": 135.0}))
        assert msg.startswith("unbounded model") and "3.0 states" in msg
        assert model_flags(replace(rec, metrics={k: v for k, v in rec.metrics.items() if k != "error_bound_deg"})) == ()
    finally:
        ws.close()
