"""CSV export (atomic, with features) and its round trip through import; backup."""

from __future__ import annotations

import csv
import sqlite3
from pathlib import Path

import numpy as np
import pytest

from cpd_viewer.errors import StoreError
from cpd_viewer.store import FeatureCache, LabelStore

from ._util import CFG


def _read(path: Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture
def cache_with_features(small, tmp_path: Path) -> tuple[FeatureCache, dict[str, np.ndarray]]:
    rng = np.random.default_rng(3)
    cache = FeatureCache(tmp_path / "features")
    vectors = {}
    for i in (0, 1, 2, 6):  # s3 failed: a failure record, no vector
        scan = small.store.get_scan(small.s[i])
        vectors[scan.sha256] = (rng.standard_normal(16) * 10 ** rng.uniform(-6, 6, 16)).astype(np.float32)
        cache.put(scan.sha256, CFG, vectors[scan.sha256])
    cache.put_failure(small.store.get_scan(small.s[3]).sha256, CFG, "crop", "41 rod points < 500")
    yield cache, vectors
    cache.close()


def test_export_round_trip_with_features(small, cache_with_features, tmp_path: Path) -> None:
    cache, vectors = cache_with_features
    store = small.store
    store.add_label(small.s[0], 135, "loosen", "bob", CFG, model_version=1, suggestion_deg=95.0,
                    suggestion_std_deg=3.0, blind=True, note='a "quoted", note')  # fmt: skip
    out = tmp_path / "labels.csv"
    assert store.export_labels_csv(out, cache.lookup(CFG)) == 5
    rows = _read(out)
    assert list(rows[0])[:19] == [
        "scan_id", "sha256", "path", "fastener_id", "fastener_type", "units", "angle_deg",
        "state", "direction", "annotator", "labelled_at", "config_hash", "model_version",
        "suggestion_deg", "suggestion_std_deg", "blind", "note", "flags", "flag_reasons",
    ]  # fmt: skip
    assert list(rows[0])[19:] == [f"f{i}" for i in range(16)]
    by_id = {int(r["scan_id"]): r for r in rows}
    assert sorted(by_id) == sorted(small.s[i] for i in (0, 1, 2, 3, 6))  # labelled scans only
    for scan_id, r in by_id.items():
        label = store.current_label(scan_id)
        assert (int(r["angle_deg"]), r["direction"], r["annotator"], r["labelled_at"]) == (
            label.angle_deg, label.direction, label.annotator, label.created_at)  # fmt: skip
        assert int(r["state"]) == label.state and r["sha256"] == store.get_scan(scan_id).sha256
        feats = [r[f"f{i}"] for i in range(16)]
        if r["sha256"] in vectors:  # exact float32 round trip
            np.testing.assert_array_equal(np.array(feats, dtype=np.float32), vectors[r["sha256"]])
        else:
            assert feats == [""] * 16  # s3 has no features: empty, never zeros
    r0 = by_id[small.s[0]]
    assert (r0["note"], r0["blind"], r0["suggestion_deg"], r0["model_version"]) == (
        'a "quoted", note',
        "1",
        "95.0",
        "1",
    )
    assert by_id[small.s[2]]["flags"] == "bad_scan"
    assert by_id[small.s[2]]["flag_reasons"] == "bad_scan: half the clip occluded"
    assert by_id[small.s[1]]["flags"] == "unsure"

    # ... and back into a fresh workspace: the same scans and current labels
    other = LabelStore(tmp_path / "other.sqlite")
    report = other.import_labels_csv(out)
    assert (report.scans_added, report.labels_added, report.unchanged) == (5, 5, 0)
    for r in rows:
        scan = other.scan_by_sha256(r["sha256"])
        label = other.current_label(scan.id)
        got = (scan.path, scan.fastener_id, label.angle_deg, label.direction, label.annotator, label.config_hash)
        assert got == (
            r["path"],
            r["fastener_id"],
            int(r["angle_deg"]),
            r["direction"],
            r["annotator"],
            r["config_hash"],
        )
    assert other.import_labels_csv(out).unchanged == 5  # idempotent
    assert other.counts().per_state == {a: n for a, n in store.counts().per_state.items()}
    other.close()


def test_export_is_atomic(small, tmp_path: Path) -> None:
    out = tmp_path / "labels.csv"
    out.write_text("previous export\n")

    def broken_lookup(sha256: str) -> np.ndarray:
        raise RuntimeError("feature store went away")

    with pytest.raises(RuntimeError):
        small.store.export_labels_csv(out, broken_lookup)
    assert out.read_text() == "previous export\n"
    with pytest.raises(StoreError, match="different lengths"):
        small.store.export_labels_csv(out, lambda sha: np.zeros(3 if sha < "8" else 4))
    assert out.read_text() == "previous export\n"
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".labels")) == []  # no temp left
    assert small.store.export_labels_csv(out, include_unlabelled=True) == 8
    rows = _read(out)
    assert len(rows) == 8 and sum(r["angle_deg"] == "" for r in rows) == 3 and "f0" not in rows[0]


def test_import_errors_name_the_line_and_write_nothing(store: LabelStore, tmp_path: Path) -> None:
    bad = tmp_path / "manifest.csv"
    bad.write_text(
        "sha256,path,angle_deg,direction,annotator\n"
        f"{'a' * 64},a.pcd,90,tighten,ann\n"
        f"{'b' * 64},b.pcd,100,tighten,ann\n"
    )
    with pytest.raises(StoreError, match=r"manifest.csv:3: angle_deg must be one of"):
        store.import_labels_csv(bad)
    assert store.counts().total == 0  # the first row was rolled back too
    with pytest.raises(StoreError, match="needs columns sha256 and path"):
        (tmp_path / "x.csv").write_text("file,angle\na,90\n")
        store.import_labels_csv(tmp_path / "x.csv")


def test_backup_is_a_consistent_single_file(small, tmp_path: Path) -> None:
    dest = small.store.backup(tmp_path / "backup.sqlite")
    assert not Path(f"{dest}-wal").exists()
    conn = sqlite3.connect(dest)
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "delete"
    conn.close()
    with LabelStore(dest) as copy:
        assert copy.integrity_check() == "ok"
        assert copy.counts() == small.store.counts()
        assert copy.label_history(small.s[0]) == small.store.label_history(small.s[0])
        assert copy.get_active_model() == small.store.get_active_model()
    with pytest.raises(StoreError, match="does not exist"):
        small.store.backup(tmp_path / "no" / "b.sqlite")


def test_import_accepts_the_one_readers_spellings(store: LabelStore, tmp_path: Path) -> None:
    # The same reader as the workspace's manifest import: direction spellings and "90.0" angles.
    f = tmp_path / "labels.csv"
    f.write_text(
        "sha256,path,angle_deg,direction,annotator\n"
        f"{'a' * 64},a.pcd,90.0,Tightening,ann\n"
        f"{'b' * 64},b.pcd,270,-,ann\n"
        f"{'c' * 64},c.pcd,,,ann\n"
    )
    report = store.import_labels_csv(f)
    assert (report.scans_added, report.labels_added) == (3, 2)
    labels = [store.current_label(store.scan_by_sha256(c * 64).id) for c in "abc"]
    assert [(lab.angle_deg, lab.direction) for lab in labels[:2]] == [(90, "tighten"), (270, "loosen")]
    assert labels[2] is None
    bad = tmp_path / "bad.csv"
    bad.write_text(f"sha256,path,angle_deg,direction\n{'d' * 64},d.pcd,90,sideways\n")
    with pytest.raises(StoreError, match=r"bad.csv:2: direction must be tighten or loosen, got 'sideways'"):
        store.import_labels_csv(bad, annotator="ann")
    bad.write_text(f"sha256,path,angle_deg,direction\n{'d' * 64},d.pcd,90,\n")
    with pytest.raises(StoreError, match=r"bad.csv:2: direction must be"):  # required without a default
        store.import_labels_csv(bad, annotator="ann")


def test_the_csv_cell_parsers() -> None:
    from cpd_viewer.store import parse_angle, parse_direction, row_label

    assert [parse_direction(s) for s in ("tighten", " T ", "+", "UP", "loosening", "l", "-", "down")] == [
        "tighten"] * 4 + ["loosen"] * 4  # fmt: skip
    assert parse_angle("45") == parse_angle(" 45.0 ") == 45
    for bad in ("44.9", "nan", "abc", "315", ""):
        with pytest.raises(ValueError, match="angle_deg must be one of"):
            parse_angle(bad)
    assert row_label({"angle_deg": "", "direction": "t"}) is None
    assert row_label({"angle_deg": "0"}, default_direction="tighten") == (0, "tighten")
