"""Schema: migrations from the frozen v1 file, refusal of newer/corrupt/foreign files, append-only triggers."""

from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path

import pytest

from cpd_viewer.errors import StoreError
from cpd_viewer.store import MIGRATIONS, SCHEMA_VERSION, FeatureCache, LabelStore
from cpd_viewer.store import labels as labels_module

from ._util import CFG, DATA, sha

V1 = DATA / "labels_v1.sqlite"


def _schema(path: Path) -> list[tuple[str, str, str]]:
    db = sqlite3.connect(path)
    rows = db.execute("SELECT type, name, sql FROM sqlite_master WHERE sql IS NOT NULL ORDER BY name").fetchall()
    db.close()
    return [(t, n, " ".join(s.split())) for t, n, s in rows]


@pytest.fixture
def v1_copy(tmp_path: Path) -> Path:
    dest = tmp_path / "cpd_viewer.sqlite"
    shutil.copyfile(V1, dest)
    return dest


# -- migrations ------------------------------------------------------------------------------
def test_the_shipped_v1_migration_was_not_edited(tmp_path: Path) -> None:
    fresh = tmp_path / "fresh.sqlite"
    db = sqlite3.connect(fresh, isolation_level=None)
    for statement in MIGRATIONS[0]:
        db.execute(statement)
    db.close()
    assert _schema(fresh) == _schema(V1)


def test_v1_database_upgrades_keeping_its_data(v1_copy: Path) -> None:
    with LabelStore(v1_copy) as store:
        assert store.schema_version == SCHEMA_VERSION == 4
        assert store.integrity_check() == "ok"
        scans = [store.get_scan(i) for i in (1, 2, 3, 4)]
        assert [s.path for s in scans] == ["scans/f01_000.pcd", "scans/f01_090.pcd", "scans/f02_270.pcd",
                                          "scans/f02_new.pcd"]  # fmt: skip
        assert scans[0].meta == {} and scans[0].fastener_id is None
        # added_at backfilled: the first label's time, else the migration time
        assert scans[1].added_at == "2026-01-05T09:01:00.000Z"
        assert scans[3].added_at.endswith("Z") and scans[3].added_at > "2026-01-07"
        # labels kept, as 'label' events, the correction current
        history = store.label_history(2)
        assert [(e.kind, e.angle_deg, e.annotator, e.model_version) for e in history] == [
            ("label", 45, "alice", None), ("label", 90, "bob", 1)]  # fmt: skip
        assert history[0].blind is False and history[0].note is None
        assert store.current_label(2).angle_deg == 90 and store.current_label(4) is None
        c = store.counts()
        assert (c.total, c.labelled, c.per_state[270]) == (4, 3, 1)
        # the v2 features work on migrated data
        assert store.undo_label(2, "carol").angle_deg == 90
        assert store.current_label(2).angle_deg == 45
        store.add_flag(3, "unsure", "carol")
        assert store.add_scan("copy.pcd", sha("f01 at 0")) == 1  # the v1 sha256 still identifies it
        assert store.add_scan("new.pcd", sha("new content"), fastener_id="f03") == 5
    with LabelStore(v1_copy) as store:  # re-open: nothing to migrate, data still there
        assert store.current_label(2).angle_deg == 45 and store.counts().flagged == 1
    conn = sqlite3.connect(v1_copy)
    with pytest.raises(sqlite3.IntegrityError, match="append-only"):
        conn.execute("DELETE FROM label_events WHERE id = 1")  # migrated rows are protected too
    conn.close()


def test_failed_migration_changes_nothing(v1_copy: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    broken = [*MIGRATIONS, ("CREATE TABLE v3_table (a)", "INSERT INTO no_such_table VALUES (1)")]
    monkeypatch.setattr(labels_module, "MIGRATIONS", broken)
    before = _schema(v1_copy)
    with pytest.raises(
        StoreError, match=rf"migration v{SCHEMA_VERSION} -> v{SCHEMA_VERSION + 1} failed, database left at v1"
    ) as err:
        LabelStore(v1_copy)
    assert str(v1_copy) in str(err.value) and "\n" not in str(err.value)
    assert _schema(v1_copy) == before  # v1 -> v2 rolled back too: all or nothing
    db = sqlite3.connect(v1_copy)
    assert db.execute("PRAGMA user_version").fetchone()[0] == 1
    assert db.execute("SELECT count(*) FROM label_events").fetchone()[0] == 4
    db.close()


def test_newer_schema_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "cpd_viewer.sqlite"
    LabelStore(path).close()
    db = sqlite3.connect(path)
    db.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 5}")
    db.close()
    with pytest.raises(StoreError) as err:
        LabelStore(path)
    msg = str(err.value)
    assert str(path) in msg and f"v{SCHEMA_VERSION + 5}" in msg and "newer" in msg and "\n" not in msg
    db = sqlite3.connect(path)
    assert db.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION + 5  # untouched
    db.close()


# -- files that are not ours -------------------------------------------------------------------
def _corrupt_files(tmp_path: Path) -> dict[str, Path]:
    files = {}
    files["text"] = tmp_path / "notes.sqlite"
    files["text"].write_text("these are my notes, not a database\n" * 50)
    files["random"] = tmp_path / "random.sqlite"
    files["random"].write_bytes(bytes(range(256)) * 40)
    real = tmp_path / "header.sqlite"
    s = LabelStore(real)
    s.add_scan("a", sha("a"))
    s.close()
    with open(real, "r+b") as f:  # destroy the SQLite header
        f.write(b"\x00" * 100)
    files["header"] = real
    foreign = tmp_path / "foreign.sqlite"
    db = sqlite3.connect(foreign)
    db.execute("CREATE TABLE photos (id INTEGER PRIMARY KEY, name TEXT)")
    db.commit()
    db.close()
    files["foreign"] = foreign
    return files


@pytest.mark.parametrize("kind", ["text", "random", "header", "foreign"])
def test_corrupt_or_foreign_file_is_refused_in_one_line(tmp_path: Path, kind: str) -> None:
    path = _corrupt_files(tmp_path)[kind]
    before = path.read_bytes()
    with pytest.raises(StoreError) as err:
        LabelStore(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}: ") and "\n" not in msg, msg
    assert path.read_bytes() == before  # not "repaired", not converted to WAL


def test_corrupt_feature_cache_is_refused(tmp_path: Path) -> None:
    (tmp_path / "features.sqlite").write_text("garbage " * 100)
    with pytest.raises(StoreError, match=r"features.sqlite: not a feature cache or corrupt"):
        FeatureCache(tmp_path)
    other = tmp_path / "labels"
    other.mkdir()
    LabelStore(other / "features.sqlite").close()  # a labels database where the cache should be
    with pytest.raises(StoreError, match="not a cpd_viewer feature cache"):
        FeatureCache(other)


def test_missing_directory_and_create_false(tmp_path: Path) -> None:
    with pytest.raises(StoreError, match="does not exist"):
        LabelStore(tmp_path / "nope" / "cpd_viewer.sqlite")
    with pytest.raises(StoreError, match="no such labels database"):
        LabelStore(tmp_path / "cpd_viewer.sqlite", create=False)
    with pytest.raises(StoreError, match="is a directory"):
        LabelStore(tmp_path)


def test_wal_and_pragmas(store: LabelStore) -> None:
    conn = store._db.conn
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert conn.execute("PRAGMA foreign_keys").fetchone()[0] == 1
    assert conn.execute("PRAGMA busy_timeout").fetchone()[0] == 30_000
    assert conn.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
    assert conn.isolation_level is None


# -- append-only history ---------------------------------------------------------------------
@pytest.mark.parametrize(
    "sql",
    [
        "UPDATE label_events SET angle_deg = 0",
        "DELETE FROM label_events",
        "UPDATE flag_events SET reason = 'x'",
        "DELETE FROM flag_events",
        "UPDATE models SET metrics = '{}'",
        "DELETE FROM models",
    ],
)
def test_history_tables_refuse_update_and_delete(small, sql: str) -> None:
    conn = sqlite3.connect(small.store.path)
    with pytest.raises(sqlite3.IntegrityError, match="append-only"):
        conn.execute(sql)
    conn.close()
    with pytest.raises(StoreError, match="append-only"), small.store.transaction() as db:
        db.execute(sql)


def test_scan_identity_and_referenced_scans_are_protected(small) -> None:
    conn = sqlite3.connect(small.store.path)
    conn.execute("PRAGMA foreign_keys = ON")
    with pytest.raises(sqlite3.IntegrityError, match="sha256"):
        conn.execute("UPDATE scans SET sha256 = ? WHERE id = ?", ("0" * 64, small.s[0]))
    conn.execute("UPDATE scans SET path = 'moved/f0_0.pcd' WHERE id = ?", (small.s[0],))  # a move is fine
    with pytest.raises(sqlite3.IntegrityError, match="FOREIGN KEY"):
        conn.execute("DELETE FROM scans WHERE id = ?", (small.s[0],))
    conn.rollback()
    conn.close()


def test_retract_events_are_checked_by_the_database(small) -> None:
    conn = sqlite3.connect(small.store.path)
    first = small.store.current_label(small.s[0]).id
    insert = """INSERT INTO label_events (scan_id, angle_deg, direction, annotator, created_at, config_hash,
                kind, retracts) VALUES (?, 90, 'tighten', 'x', 't', ?, 'retract', ?)"""
    with pytest.raises(sqlite3.IntegrityError, match="same scan"):
        conn.execute(insert, (small.s[1], CFG, first))  # another scan's label
    with pytest.raises(sqlite3.IntegrityError, match="same scan"):
        conn.execute(insert, (small.s[0], CFG, None))  # a retract of nothing
    conn.execute(insert, (small.s[0], CFG, first))
    with pytest.raises(sqlite3.IntegrityError, match="UNIQUE"):
        conn.execute(insert, (small.s[0], CFG, first))  # twice
    conn.rollback()
    conn.close()
