"""Write ``labels_v1.sqlite``: a workspace database as schema v1 (the first migration only) left it.

Run once, commit the output, never regenerate it after MIGRATIONS[0] shipped: the frozen file is
what an old installation has on disk, and ``test_migrations.py`` checks that
(a) its schema is exactly what MIGRATIONS[0] creates (a shipped migration was not edited) and
(b) opening it with LabelStore upgrades it to the current version with every row kept.

    .venv/bin/python tests/store/data/make_v1_db.py
"""

from __future__ import annotations

import hashlib
import sqlite3
from pathlib import Path

from cpd_viewer.store.schema import MIGRATIONS

OUT = Path(__file__).resolve().parent / "labels_v1.sqlite"

SCANS = [  # id, path, content
    (1, "scans/f01_000.pcd", "f01 at 0"),
    (2, "scans/f01_090.pcd", "f01 at 90"),
    (3, "scans/f02_270.pcd", "f02 at 270"),
    (4, "scans/f02_new.pcd", "f02 unlabelled"),
]
LABELS = [  # scan_id, angle_deg, direction, annotator, created_at, config_hash, model_version
    (1, 0, "loosen", "alice", "2026-01-05T09:00:00.000Z", "0123456789abcdef", None),
    (2, 45, "tighten", "alice", "2026-01-05T09:01:00.000Z", "0123456789abcdef", None),
    (2, 90, "tighten", "bob", "2026-01-06T10:00:00.000Z", "0123456789abcdef", 1),  # a correction
    (3, 270, "tighten", "bob", "2026-01-06T10:05:00.000Z", "fedcba9876543210", 1),
]


def main() -> None:
    OUT.unlink(missing_ok=True)
    db = sqlite3.connect(OUT, isolation_level=None)
    db.execute("PRAGMA page_size = 1024")  # a small file
    db.execute("PRAGMA journal_mode = DELETE")  # a single file, as an old install might have it
    db.execute("BEGIN")
    for statement in MIGRATIONS[0]:
        db.execute(statement)
    db.execute("PRAGMA user_version = 1")
    db.executemany(
        "INSERT INTO scans (id, path, sha256) VALUES (?, ?, ?)",
        [(i, p, hashlib.sha256(c.encode()).hexdigest()) for i, p, c in SCANS],
    )
    db.executemany(
        """INSERT INTO label_events (scan_id, angle_deg, direction, annotator, created_at, config_hash, model_version)
           VALUES (?, ?, ?, ?, ?, ?, ?)""",
        LABELS,
    )
    db.execute("COMMIT")
    db.execute("VACUUM")
    db.close()


if __name__ == "__main__":
    main()
