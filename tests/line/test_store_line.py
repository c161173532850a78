"""The store's line part: fasteners by position, inspections, inspection scans, estimates."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from cpd_viewer.errors import StoreError
from cpd_viewer.store import LabelStore, LinePosition, ScanEstimate
from cpd_viewer.store.line import positions_from_mapping


def _sha(i: int) -> str:
    return f"{i:064x}"


@pytest.fixture
def store(tmp_path: Path):
    s = LabelStore(tmp_path / "cpd_viewer.sqlite")
    h = s.put_config(__import__("cpd_viewer.config", fromlist=["PipelineConfig"]).PipelineConfig())
    s.register_model(config_hash=h, trainer="lm", n_labels=10, activate=True)
    yield s
    s.close()


def test_position_key_and_label():
    p = LinePosition("L1", "1", 12.0006, 1, "left", "field")
    assert p.key() == "L1/1/12.000600/1/left/field" and p.known
    assert p.label() == "L1 track 1 km 12.0006 sleeper 1 left field"
    assert not LinePosition().known and LinePosition().key() == "/////"
    assert positions_from_mapping({"km": "12.5", "sleeper": "3", "side": " "}) == LinePosition(km=12.5, sleeper=3)
    with pytest.raises(ValueError, match="km must be a number"):
        positions_from_mapping({"km": "twelve"})
    with pytest.raises(ValueError, match="sleeper must be a whole number"):
        positions_from_mapping({"sleeper": "1.5"})
    with pytest.raises(ValueError, match="km must be finite"):
        positions_from_mapping({"km": "nan"})


def test_fasteners_are_idempotent_by_key_and_positions_fill_in(store):
    ids = store.put_line_fasteners([("a", LinePosition(km=1.0)), ("b", LinePosition())])
    again = store.put_line_fasteners([("b", LinePosition("L1", km=1.0006, side="left")), ("a", LinePosition())])
    assert ids == again and ids["a"] != ids["b"]
    b = store.line_fastener("b")
    assert (
        b.position == LinePosition("L1", None, 1.0006, None, "left", None) and store.line_fastener(ids["a"]).key == "a"
    )
    assert store.line_fastener("a").position.km == 1.0  # an unknown field keeps what was stored
    assert [f.key for f in store.line_fasteners()] == ["a", "b"]  # line order (km)
    with pytest.raises(ValueError, match="fastener key"):
        store.put_line_fasteners([("", LinePosition())])


def test_inspections_scans_estimates_and_history(store):
    mv = store.get_active_model().version
    fid = store.put_line_fasteners(
        [(k, LinePosition("L1", "1", 12 + i * 0.0006, i, "left", "field")) for i, k in enumerate(("f0", "f1"))]
    )
    scans = store.add_scans([{"path": f"s{i}.ply", "sha256": _sha(i)} for i in range(4)])
    i2 = store.put_inspection("i2", inspected_at="2026-06-01T08:00:00Z")
    store.put_inspection("i1", inspected_at="2026-03-01T08:00:00Z", source="m.csv")
    assert store.put_inspection("i1", source="other.csv").source == "m.csv"  # the first source stays
    assert [i.id for i in store.list_inspections()] == ["i1", "i2"]  # by inspection time, not creation
    assert i2.model_version is None and store.previous_inspection("i2").id == "i1"
    assert store.previous_inspection("i1") is None
    store.put_inspection_scans("i1", [(fid["f0"], scans[0], None), (fid["f1"], scans[1], None)])
    store.put_inspection_scans("i2", [(fid["f0"], scans[2], "2026-06-01T08:01:00Z"), (fid["f1"], scans[3], None)])
    for iid in ("i1", "i2"):
        store.set_inspection_batch(iid, model_version=mv, config_hash="h", feature_key="k")
    store.put_scan_estimates(
        [
            ScanEstimate(scans[0], mv, "k", True, angle_deg=270.0, std_deg=3.0),
            ScanEstimate(scans[1], mv, "k", True, angle_deg=268.0, std_deg=2.0, flags=("checks: thin",)),
            ScanEstimate(scans[2], mv, "k", True, angle_deg=130.0, std_deg=4.0),
            ScanEstimate(scans[3], mv, "k", False, "crop", "no rod points"),
        ]
    )
    rows = store.inspection_rows("i2")
    assert [r.fastener.key for r in rows] == ["f0", "f1"] and rows[0].scanned_at == "2026-06-01T08:01:00Z"
    assert rows[0].estimate.angle_deg == 130.0 and rows[1].estimate.failed_stage == "crop"
    assert store.inspection_rows("i1")[1].estimate.flags == ("checks: thin",)
    assert store.inspection_rows("i2", model_version=mv + 1)[0].estimate is None  # another model: nothing yet
    hist = store.fastener_history(fid["f0"])
    assert [(i.id, s, e.angle_deg) for i, s, e in hist] == [("i1", scans[0], 270.0), ("i2", scans[2], 130.0)]
    # a re-scan replaces the fastener's scan in that inspection; an estimate is replaced, not duplicated
    store.put_inspection_scans("i2", [(fid["f1"], scans[1], None)])
    assert store.inspection_rows("i2")[1].scan_id == scans[1]
    store.put_scan_estimates([ScanEstimate(scans[2], mv, "k", True, angle_deg=135.0, std_deg=1.0)])
    assert store.scan_estimates(mv, "k", [scans[2]])[scans[2]].angle_deg == 135.0
    assert store.inspection_scan_paths("i1") == {"s0.ply": scans[0], "s1.ply": scans[1]}
    with pytest.raises(StoreError, match="no inspection 'nope'"):
        store.inspection_rows("nope")
    with pytest.raises(StoreError, match="no inspection 'nope'"):
        store.put_inspection_scans("nope", [])
    with pytest.raises(ValueError, match="failed_stage exactly"):
        store.put_scan_estimates([ScanEstimate(scans[0], mv, "k", False)])
    with pytest.raises(ValueError, match="needs angle_deg"):
        store.put_scan_estimates([ScanEstimate(scans[0], mv, "k", True)])


def test_references_and_relative_estimates_beside_the_absolute(store):
    mv = store.get_active_model().version
    fid = store.put_line_fasteners([("f0", LinePosition(km=1.0))])["f0"]
    ref, cur = store.add_scans(
        [
            {"path": "ref.ply", "sha256": _sha(1), "fastener_id": "f0"},
            {"path": "cur.ply", "sha256": _sha(2), "fastener_id": "f0"},
        ]
    )
    store.set_reference(ref, 270.0, annotator="t")  # the store's one record of references
    assert store.line_fastener("f0").reference_scan_id == ref and store.line_fastener(fid).key == "f0"
    store.put_scan_estimates([ScanEstimate(cur, mv, "k", True, angle_deg=200.0, std_deg=5.0)])
    assert store.put_relative_estimates(mv, "k", "rel-gap", [(cur, ref, 180.0, 2.0)]) == 1
    e = store.scan_estimates(mv, "k")[cur]
    assert (e.angle_deg, e.relative_angle_deg, e.relative_std_deg, e.relative_method, e.reference_scan_id) == (
        200.0,
        180.0,
        2.0,
        "rel-gap",
        ref,
    )
    store.put_scan_estimates([ScanEstimate(cur, mv, "k", True, angle_deg=201.0, std_deg=5.0)])  # a re-run
    assert store.scan_estimates(mv, "k")[cur].relative_angle_deg == 180.0  # keeps the relative estimate
    store.put_scan_estimates(
        [
            ScanEstimate(
                cur,
                mv,
                "k",
                True,
                angle_deg=201.0,
                std_deg=5.0,
                reference_scan_id=ref,
                relative_angle_deg=175.0,
                relative_std_deg=1.0,
                relative_method="m",
            )
        ]
    )
    assert store.scan_estimates(mv, "k")[cur].relative_angle_deg == 175.0
    with pytest.raises(StoreError, match="has no estimate"):
        store.put_relative_estimates(mv, "k", "rel-gap", [(ref, ref, 0.0, None)])
    store.clear_reference("f0")
    assert store.line_fastener("f0").reference_scan_id is None


def test_line_tables_refuse_bad_rows_at_the_database(store, tmp_path):
    con = sqlite3.connect(tmp_path / "cpd_viewer.sqlite")
    with pytest.raises(sqlite3.IntegrityError):
        con.execute("INSERT INTO line_fasteners (key, created_at) VALUES ('', 'now')")
    with pytest.raises(sqlite3.IntegrityError):  # an ok estimate without an angle
        con.execute(
            "INSERT INTO scan_estimates (scan_id, model_version, feature_key, ok, created_at) "
            "VALUES (1, 1, 'k', 1, 'now')"
        )
    con.close()
