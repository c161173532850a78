"""LabelStore semantics: scans, undo, history, flags, counts, browser filters, models, training set."""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path

import pytest

from cpd_viewer.config import PipelineConfig, config_hash, config_to_dict
from cpd_viewer.errors import StoreError
from cpd_viewer.store import ANGLES_DEG, LabelStore, ScanFilter, sha256_file

from ._util import CFG, sha


def _utc(ts: str) -> datetime:
    t = datetime.fromisoformat(ts)
    assert t.tzinfo is not None and t.utcoffset().total_seconds() == 0, ts
    assert ts.endswith("Z"), ts
    return t


# -- scans -------------------------------------------------------------------------------------
def test_add_scan_is_idempotent_by_content(store: LabelStore) -> None:
    a = store.add_scan("scans/a.pcd", sha("a"), fastener_id="f1", meta={"true_angle_deg": 90.0})
    again = store.add_scan("elsewhere/a_copy.pcd", sha("a"), fastener_id="other")
    b = store.add_scan("scans/b.pcd", sha("b"))
    assert again == a != b
    scan = store.get_scan(a)
    assert (scan.path, scan.fastener_id, scan.meta) == ("scans/a.pcd", "f1", {"true_angle_deg": 90.0})
    assert store.scan_by_sha256(sha("b")).id == b
    assert store.get_scan(999) is None and store.scan_by_sha256(sha("zz")) is None
    _utc(scan.added_at)
    assert store.add_scans([{"path": "c", "sha256": sha("c")}, {"path": "a2", "sha256": sha("a")}])[1] == a


def test_add_scan_hashes_the_file(store: LabelStore, tmp_path: Path) -> None:
    f = tmp_path / "scans" / "x.pcd"
    f.parent.mkdir()
    f.write_bytes(b"VERSION .7\n" * 1000)
    scan_id = store.add_scan("scans/x.pcd")  # relative to the workspace directory
    assert store.get_scan(scan_id).sha256 == sha256_file(f)
    assert store.resolve(store.get_scan(scan_id)) == f
    with pytest.raises(StoreError, match="missing.pcd"):
        store.add_scan("scans/missing.pcd")


def test_bad_arguments_raise_value_error(store: LabelStore) -> None:
    s = store.add_scan("a", sha("a"))
    for angle in (30, 300, -45, "90", True, None, 90.5):
        with pytest.raises(ValueError, match="angle_deg"):
            store.add_label(s, angle, "tighten", "ann", CFG)
    with pytest.raises(ValueError, match="direction"):
        store.add_label(s, 90, "tight", "ann", CFG)
    with pytest.raises(ValueError, match="annotator"):
        store.add_label(s, 90, "tighten", "", CFG)
    with pytest.raises(ValueError, match="sha256"):
        store.add_scan("b", "not-a-hash")
    with pytest.raises(ValueError, match="flag"):
        store.add_flag(s, "broken", "ann")
    with pytest.raises(StoreError, match="no scan with id 42"):
        store.add_label(42, 90, "tighten", "ann", CFG)
    assert store.add_label(s, 90.0, "tighten", "ann", CFG)  # an integral float is fine
    assert store.label_history(s)[-1].angle_deg == 90


# -- labels: undo and history ---------------------------------------------------------------------
def test_undo_walks_back_and_redo_is_a_new_label(store: LabelStore) -> None:
    s = store.add_scan("a", sha("a"))
    other = store.add_scan("b", sha("b"))
    store.add_label(other, 270, "tighten", "bob", CFG)
    assert store.undo_label(s, "ann") is None  # nothing to undo, nothing written
    first = store.add_label(s, 90, "tighten", "ann", CFG, model_version=3, suggestion_deg=101.5,
                            suggestion_std_deg=7.25, blind=True, note="clip slightly occluded")  # fmt: skip
    second = store.add_label(s, 135, "tighten", "ann", CFG)
    assert store.current_label(s).id == second
    undone = store.undo_label(s, "ann")
    assert undone.id == second and store.current_label(s).id == first
    assert store.undo_label(s, "ann").id == first
    assert store.current_label(s) is None
    assert store.undo_label(s, "ann") is None
    redo = store.add_label(s, 180, "loosen", "ann", CFG)
    assert store.current_label(s).id == redo
    assert store.current_label(other).angle_deg == 270  # the other scan untouched

    history = store.label_history(s)
    assert [(e.kind, e.angle_deg, e.retracts) for e in history] == [
        ("label", 90, None), ("label", 135, None), ("retract", 135, second), ("retract", 90, first),
        ("label", 180, None),
    ]  # fmt: skip
    assert [e.id for e in history] == sorted(e.id for e in history)
    assert [_utc(e.created_at) for e in history] == sorted(_utc(e.created_at) for e in history)
    h0 = history[0]
    assert (h0.model_version, h0.suggestion_deg, h0.suggestion_std_deg, h0.blind, h0.note, h0.state) == (
        3, 101.5, 7.25, True, "clip slightly occluded", 3)  # fmt: skip


def test_undo_with_expected_event_only_undoes_that_label(store: LabelStore) -> None:
    s = store.add_scan("a", sha("a"))
    mine = store.add_label(s, 90, "tighten", "ann", CFG)
    theirs = store.add_label(s, 45, "tighten", "bob", CFG)  # another browser, meanwhile
    assert store.undo_label(s, "ann", expected_event_id=mine) is None
    assert store.current_label(s).id == theirs and len(store.label_history(s)) == 2
    assert store.undo_label(s, "bob", expected_event_id=theirs).id == theirs


def test_transaction_groups_calls_atomically(store: LabelStore) -> None:
    s = store.add_scan("a", sha("a"))
    with pytest.raises(RuntimeError), store.transaction():
        store.add_label(s, 90, "tighten", "ann", CFG)
        store.add_flag(s, "unsure", "ann")
        raise RuntimeError("the browser went away")
    assert store.label_history(s) == [] and store.flag_history(s) == []
    with store.transaction():
        store.add_label(s, 90, "tighten", "ann", CFG)
        store.add_flag(s, "unsure", "ann")
    assert store.current_label(s).angle_deg == 90 and set(store.current_flags(s)) == {"unsure"}


# -- flags ---------------------------------------------------------------------------------------
def test_flags_raise_and_clear(store: LabelStore) -> None:
    s = store.add_scan("a", sha("a"))
    assert store.current_flags(s) == {}
    store.add_flag(s, "unsure", "ann")
    store.add_flag(s, "bad_scan", "ann", "no clip visible")
    assert set(store.current_flags(s)) == {"unsure", "bad_scan"}
    assert store.current_flags(s)["bad_scan"].reason == "no clip visible"
    store.add_flag(s, "clear", "ann", clears="unsure")
    assert set(store.current_flags(s)) == {"bad_scan"}
    store.add_flag(s, "unsure", "bob")
    store.add_flag(s, "clear", "ann")  # everything
    assert store.current_flags(s) == {}
    store.add_flag(s, "bad_scan", "bob", "motion blur")
    assert store.current_flags(s)["bad_scan"].annotator == "bob"
    assert [f.flag for f in store.flag_history(s)] == ["unsure", "bad_scan", "clear", "unsure", "clear", "bad_scan"]
    with pytest.raises(ValueError, match="clears"):
        store.add_flag(s, "unsure", "ann", clears="bad_scan")


# -- counts and browser filters ---------------------------------------------------------------
def test_counts(small) -> None:
    c = small.store.counts(config_hash=CFG)
    assert (c.total, c.labelled, c.unlabelled) == (8, 5, 3)
    assert c.per_state == {0: 1, 45: 1, 90: 1, 135: 0, 180: 1, 225: 0, 270: 1}
    assert list(c.per_state) == list(ANGLES_DEG)
    assert c.per_direction == {"tighten": 3, "loosen": 2}
    assert c.per_state_direction[(180, "loosen")] == 1 and c.per_state_direction[(180, "tighten")] == 0
    assert (c.flagged, c.per_flag) == (3, {"unsure": 2, "bad_scan": 1})
    assert c.stage_failed == 2
    assert small.store.counts().stage_failed is None
    small.store.undo_label(small.s[0], "ann")
    assert small.store.counts().per_state[90] == 0 and small.store.counts().labelled == 4


def ids(small, f: ScanFilter | str) -> list[int]:
    got = [r.scan.id for r in small.store.list_scans(f)]
    assert small.store.scan_ids(f) == got
    return [small.s.index(i) for i in got]


def test_filters(small) -> None:
    assert ids(small, "all") == [0, 1, 2, 3, 4, 5, 6, 7]
    assert ids(small, "labelled") == [0, 1, 2, 3, 6]
    assert ids(small, "unlabelled") == [4, 5, 7]
    assert ids(small, ScanFilter(state_deg=180)) == [1]
    assert ids(small, ScanFilter(direction="tighten")) == [0, 2, 6]
    assert ids(small, "flagged") == [1, 2, 5]
    assert ids(small, ScanFilter(flag="unsure")) == [1, 5]
    assert ids(small, ScanFilter(flagged=False)) == [0, 3, 4, 6, 7]
    assert ids(small, "stage_failed") == [3, 5]
    assert ids(small, ScanFilter(stage_failed=True, config_hash="other")) == []
    assert ids(small, ScanFilter(fastener_id="f1")) == [2, 3]
    assert ids(small, ScanFilter(path_contains="F3_6")) == [6]
    with pytest.raises(ValueError, match="unknown scan filter"):
        small.store.list_scans("sideways")


def test_disagree_filter(small) -> None:
    # |prediction - label|: s0 5, s1 80, s2 2, s3 50; s6 has no prediction.
    assert ids(small, "disagree") == [1, 3]  # largest disagreement first
    assert ids(small, ScanFilter(disagree=True)) == [1, 3]  # id order
    assert ids(small, ScanFilter.preset("disagree", threshold_deg=60)) == [1]
    assert ids(small, ScanFilter.preset("disagree", threshold_deg=4)) == [1, 3, 0]
    assert ids(small, ScanFilter.preset("disagree", model_version=99)) == []  # no such predictions


def test_predicted_state_filter(small) -> None:
    # predictions: s0 95, s1 100, s2 268, s3 50, s4 120, s5 200, s7 10; s6 none.
    assert ids(small, ScanFilter(predicted_state_deg=90)) == [0, 1]
    assert ids(small, ScanFilter(predicted_state_deg=270)) == [2]
    assert ids(small, ScanFilter(predicted_state_deg=180)) == [5]
    assert ids(small, ScanFilter.preset("unlabelled", predicted_state_deg=135)) == [4]
    assert ids(small, ScanFilter.preset("unlabelled", predicted_state_deg=0)) == [7]
    assert ids(small, ScanFilter.preset("unlabelled", predicted_state_deg=90)) == []  # s0, s1 are labelled
    assert ids(small, ScanFilter(predicted_state_deg=90, model_version=99)) == []
    with pytest.raises(ValueError, match="predicted_state_deg"):
        ScanFilter(predicted_state_deg=100)


def test_predicted_state_filter_reads_estimates_as_nearest_state_deg(store: LabelStore) -> None:
    from cpd_viewer.store import nearest_state_deg

    estimates = [-30.0, 0.0, 22.4, 22.5, 22.6, 67.5, 112.49, 157.5, 247.6, 270.0, 300.0]
    sids = [store.add_scan(f"s{i}.pcd", sha(f"e{i}")) for i in range(len(estimates))]
    v = store.register_model(config_hash=CFG, trainer="lm", n_labels=1, metrics={}, activate=True)
    store.put_predictions(v, [(i, a, 1.0) for i, a in zip(sids, estimates, strict=True)])
    assert [nearest_state_deg(a) for a in estimates] == [0, 0, 0, 0, 45, 45, 90, 135, 270, 270, 270]
    for state in ANGLES_DEG:
        want = [i for i, a in zip(sids, estimates, strict=True) if nearest_state_deg(a) == state]
        got = [r.scan.id for r in store.list_scans(ScanFilter(predicted_state_deg=state))]
        assert got == want, state


def test_uncertain_first_and_queue(small) -> None:
    # std: s4 30, s2 20, s1/s3/s7 10 (a tie, kept in id order), s5 5, s0 3; s6 no prediction: last.
    assert ids(small, "uncertain") == [4, 2, 1, 3, 7, 5, 0, 6]
    assert ids(small, "queue") == [4, 7, 5]  # unlabelled, not bad, most uncertain first
    rows = small.store.list_scans("uncertain", limit=3, offset=1)
    assert [small.s.index(r.scan.id) for r in rows] == [2, 1, 3]
    r = rows[0]
    assert (r.label.angle_deg, r.flags, r.prediction.std_deg, r.prediction.model_version) == (270, ("bad_scan",), 20, 1)
    one = small.store.scan_row(small.s[2])
    assert one == next(x for x in small.store.list_scans("all") if x.scan.id == small.s[2])
    assert small.store.scan_row(999) is None
    assert small.store.scan_row(small.s[3], config_hash=CFG).failed_stage == "crop"
    failed = small.store.list_scans(ScanFilter(stage_failed=True, config_hash=CFG))
    assert [(x.failed_stage, x.failure_message) for x in failed] == [
        ("crop", "41 rod points < 500"), ("registration", "fitness 0.2 < 0.5")]  # fmt: skip


def test_uncertain_follows_the_active_model(small) -> None:
    store = small.store
    v2 = store.register_model(config_hash=CFG, trainer="adam", n_labels=5)
    store.put_predictions(v2, [(small.s[6], 45, 50.0), (small.s[4], 120, None)])
    assert ids(small, "uncertain")[0] == 4  # still model 1
    store.set_active_model(v2)
    assert ids(small, "uncertain") == [6, 0, 1, 2, 3, 4, 5, 7]  # std None ranks as unknown: id order
    assert ids(small, ScanFilter(order="uncertain", model_version=1))[0] == 4


# -- models and predictions -----------------------------------------------------------------
def test_models_registry_and_active_model(store: LabelStore) -> None:
    assert store.get_active_model() is None and store.list_models() == []
    v1 = store.register_model(config_hash=CFG, trainer="lm", n_labels=10, metrics={"rmse_deg": 12.0}, path="m1.pt")
    v2 = store.register_model(config_hash=CFG, trainer="adam", n_labels=20, activate=True)
    assert (v1, v2) == (1, 2)
    assert store.get_active_model().version == 2
    store.set_active_model(v1)
    m = store.get_active_model()
    assert (m.version, m.trainer, m.n_labels, m.metrics, m.path) == (1, "lm", 10, {"rmse_deg": 12.0}, "m1.pt")
    _utc(m.created_at)
    assert [x.version for x in store.list_models()] == [1, 2]
    with pytest.raises(StoreError, match="no model version 7"):
        store.set_active_model(7)
    store.set_active_model(None)
    assert store.get_active_model() is None


def test_predictions_are_replaced_not_duplicated(store: LabelStore) -> None:
    s = store.add_scan("a", sha("a"))
    v = store.register_model(config_hash=CFG, trainer="lm", n_labels=1)
    store.put_predictions(v, [(s, 90.0, 5.0)])
    store.put_predictions(v, [(s, 100.0, 2.5)])
    assert store.get_predictions(v) == {s: store.get_prediction(s, v)}
    p = store.get_prediction(s, v)
    assert (p.angle_deg, p.std_deg) == (100.0, 2.5)
    assert store.get_prediction(s) is None  # no active model
    with pytest.raises(StoreError, match="unknown scan"):
        store.put_predictions(v, [(999, 1.0, 1.0)])
    with pytest.raises(StoreError, match="no model version"):
        store.put_predictions(v + 1, [(s, 1.0, 1.0)])
    with pytest.raises(ValueError, match="std_deg"):
        store.put_predictions(v, [(s, 1.0, -1.0)])


def test_configs(store: LabelStore) -> None:
    cfg = PipelineConfig()
    h = store.put_config(cfg)
    assert h == config_hash(cfg) and store.put_config(cfg) == h
    assert store.get_config(h) == config_to_dict(cfg)
    assert store.get_config("nope") is None


# -- training set ----------------------------------------------------------------------------
def test_training_set_excludes_bad_and_failed(small) -> None:
    rows = small.store.training_set()
    assert [small.s.index(r.scan_id) for r in rows] == [0, 1, 3, 6]  # s2 is bad_scan
    assert [(r.angle_deg, r.direction, r.fastener_id) for r in rows][:2] == [
        (90, "tighten", "f0"),
        (180, "loosen", "f0"),
    ]
    assert [small.s.index(r.scan_id) for r in small.store.training_set(CFG)] == [0, 1, 6]  # s3 failed under CFG
    assert [small.s.index(r.scan_id) for r in small.store.training_set(CFG, include_unsure=False)] == [0, 6]
    a = LabelStore.training_set_id(rows)
    assert a == LabelStore.training_set_id(reversed(rows)) != LabelStore.training_set_id(rows[:-1])


def test_stage_status(small) -> None:
    st = small.store.get_stage_status(small.s[3], CFG)
    assert (st.ok, st.failed_stage) == (False, "crop")
    small.store.put_stage_status(small.s[3], CFG, ok=True)  # re-run after a fix: replaced
    assert small.store.get_stage_status(small.s[3], CFG).ok
    assert small.store.get_stage_status(small.s[4], CFG) is None
    with pytest.raises(ValueError, match="failed_stage"):
        small.store.put_stage_status(small.s[4], CFG, ok=False)


def test_timestamps_are_utc_iso8601(small) -> None:
    store = small.store
    for e in store.label_history(small.s[0]) + store.flag_history(small.s[1]):
        assert abs((datetime.now(UTC) - _utc(e.created_at)).total_seconds()) < 600
