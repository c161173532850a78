"""Measure the FeatureCache layout choice: SQLite blobs vs one .npy per entry + a SQLite index.

Not a test (pytest does not collect it; no test asserts a duration). Run:
    .venv/bin/python tests/store/measure_feature_cache.py [N] [P]
The figures quoted in cpd_viewer/store/features.py come from this script.
"""

from __future__ import annotations

import hashlib
import os
import sqlite3
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from cpd_viewer.store import FeatureCache


def main(n: int = 3500, p: int = 4000) -> None:
    rng = np.random.default_rng(0)
    X = rng.standard_normal((n, p)).astype(np.float32)
    shas = [hashlib.sha256(str(i).encode()).hexdigest() for i in range(n)]
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        cache = FeatureCache(d / "blob")
        t = time.perf_counter()
        for s, x in zip(shas, X, strict=True):
            cache.put(s, "cfg", x, {"fitness": 0.9})
        write = time.perf_counter() - t
        t = time.perf_counter()
        m = cache.load_matrix(shas, "cfg")
        read = time.perf_counter() - t
        assert np.array_equal(m.X, X)
        size = cache.stats().file_bytes
        cache.close()
        print(f"sqlite blobs      : put {write:.2f} s, load_matrix {read:.2f} s, {size / 1e6:.0f} MB")  # noqa: T201

        root = d / "npy"
        root.mkdir()
        db = sqlite3.connect(root / "index.sqlite", isolation_level=None)
        db.execute("PRAGMA journal_mode = WAL")
        db.execute("PRAGMA synchronous = NORMAL")
        db.execute("CREATE TABLE e (sha TEXT, cfg TEXT, file TEXT, n INT, PRIMARY KEY (sha, cfg))")
        t = time.perf_counter()
        for s, x in zip(shas, X, strict=True):
            f, part = root / f"{s}_cfg.npy", root / f".{s}.tmp.npy"
            np.save(part, x)
            os.replace(part, f)
            db.execute("BEGIN IMMEDIATE")
            db.execute("INSERT OR REPLACE INTO e VALUES (?, ?, ?, ?)", (s, "cfg", f.name, p))
            db.execute("COMMIT")
        write = time.perf_counter() - t
        t = time.perf_counter()
        files = dict(db.execute("SELECT sha, file FROM e WHERE cfg = 'cfg'").fetchall())
        Y = np.stack([np.load(root / files[s]) for s in shas])
        read = time.perf_counter() - t
        assert np.array_equal(Y, X)
        db.close()
        print(f"npy files + index : put {write:.2f} s, load {read:.2f} s")  # noqa: T201


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:3]))
