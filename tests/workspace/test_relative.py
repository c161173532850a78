"""Reference-relative feature sets in a workspace: mark a reference per fastener, train on the
change since it, estimates say they are relative (and why there is none without a reference)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from cpd_viewer.config import PipelineConfig, config_with
from cpd_viewer.workspace import TrainingSettings, Workspace, WorkspaceError


@pytest.fixture(scope="module")
def synth_dir(tmp_path_factory) -> Path:
    from cpd_viewer.synth import ScannerConfig
    from cpd_viewer.synth.dataset import generate

    out = tmp_path_factory.mktemp("relsynth")
    generate(out, n_fasteners=3, repeats=1, seed=3, scanner_cfg=ScannerConfig(scale=0.25), workers=1, progress=False)
    return out


def test_rel_top_trains_on_the_change_since_the_reference(synth_dir, tmp_path):
    ws = Workspace.init(
        tmp_path / "ws",
        cfg=config_with(PipelineConfig(), ["features.p=200"]),
        features="rel-top",
        training=TrainingSettings(n_members=2, cv_folds=2, max_iter=80),
    )
    ws.import_manifest(synth_dir / "manifest.csv", label=True)
    rows = list(csv.DictReader((synth_dir / "manifest.csv").open()))
    by_name = {Path(r["scan"]).name: r for r in rows}
    scans = ws.store.list_scans("all")
    zero = {}
    for r in scans:
        m = by_name[Path(r.scan.path).name]
        if float(m["angle_deg"]) == 0 and m["direction"] == "tighten":
            zero[r.scan.fastener_id] = r.scan.id
    assert len(zero) == 3
    # without any reference nothing can be trained
    with pytest.raises(WorkspaceError, match="no reference scan"):
        ws.retrain()
    for f, sid in sorted(zero.items())[:2]:
        ref = ws.set_reference(sid, annotator="tester")  # its label (0 degrees) is the reference state
        assert ref.angle_deg == 0.0 and ref.fastener_id == f
    res = ws.retrain()
    assert res.n_labels == 28 and any("no reference scan" in why for why in res.excluded.values())
    assert res.metrics["cv"]["rmse_deg"] < 15.0  # the bolt travel itself: a few degrees
    # estimates of the fasteners with a reference are relative, and close
    f_with = sorted(zero)[0]
    some = [r for r in scans if r.scan.fastener_id == f_with]
    errs = []
    for r in some:
        sug = ws.suggestion(r.scan.id)
        assert sug is not None and sug.relative and sug.relative_to == zero[f_with]
        errs.append(sug.angle_deg - float(by_name[Path(r.scan.path).name]["angle_deg"]))
    assert np.sqrt(np.mean(np.square(errs))) < 15.0
    # the third fastener has no reference: no estimate, and the note says what to do
    f_without = sorted(zero)[2]
    r3 = next(r for r in scans if r.scan.fastener_id == f_without)
    sug = ws.suggestion(r3.scan.id)
    assert sug is not None and not np.isfinite(sug.angle_deg) and "no reference" in sug.note
    ws.close()


def test_a_reference_needs_a_known_state(synth_dir, tmp_path):
    ws = Workspace.init(tmp_path / "ws2", cfg=config_with(PipelineConfig(), ["features.p=200"]), features="rel-gap")
    ws.import_manifest(synth_dir / "manifest.csv", label=False)
    sid = ws.store.list_scans("all")[0].scan.id
    with pytest.raises(WorkspaceError, match="label its state first"):
        ws.set_reference(sid, annotator="tester")
    ref = ws.set_reference(sid, 45.0, annotator="tester")
    assert ws.reference_of(sid) == ref
    ws.store.clear_reference(ref.fastener_id)
    assert ws.reference_of(sid) is None
    ws.close()


def test_retrain_records_a_learning_curve_and_how_many_more_fasteners(synth_dir, tmp_path):
    from cpd_viewer.workspace.learning import more_fasteners_text

    ws = Workspace.init(
        tmp_path / "ws3",
        cfg=config_with(PipelineConfig(), ["features.p=200"]),
        features="gap-plus",
        training=TrainingSettings(n_members=2, cv_folds=2, max_iter=60),
    )
    ws.import_manifest(synth_dir / "manifest.csv", label=True)
    res = ws.retrain()
    curve = res.metrics["learning_curve"]
    assert curve["labelled_fasteners"] == 3 and curve["sizes"] == [1, 2]
    assert all(0 <= p["rmse_states_mean"] < 2 for p in curve["points"].values())
    assert set(curve["fasteners_for"]) == {"0.2", "0.1"}
    text = more_fasteners_text(curve, 0.2)
    assert "0.2 states" in text
    assert "two fasteners" in more_fasteners_text(None)
    ws.close()
