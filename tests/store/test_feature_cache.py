"""FeatureCache: exact float32 round trip, failure records, concurrent writers, sha256_file."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cpd_viewer.errors import StoreError
from cpd_viewer.store import CacheEntry, FeatureCache, sha256_file

from ._util import CFG, sha
from ._worker import key, vector  # the children's deterministic content


@pytest.fixture
def cache(tmp_path: Path) -> FeatureCache:
    c = FeatureCache(tmp_path / "features")
    yield c
    c.close()


def test_put_get_round_trip(cache: FeatureCache, rng: np.random.Generator) -> None:
    x = rng.standard_normal(4000)
    cache.put(sha(1), CFG, x, {"icp_fitness": np.float64(0.93), "rod_points": np.int64(5120), "bad": float("nan")})
    e = cache.get(sha(1), CFG)
    assert e.ok and e.features.dtype == np.float32 and e.features.shape == (4000,)
    np.testing.assert_array_equal(e.features, x.astype(np.float32))
    assert e.features.flags.writeable
    assert e.diagnostics == {"icp_fitness": 0.93, "rod_points": 5120, "bad": None}
    assert e.created_at.endswith("Z")
    assert cache.get(sha(1), "othercfg") is None and cache.get(sha(2), CFG) is None
    assert (sha(1), CFG) in cache and (sha(1), "othercfg") not in cache
    cache.put(sha(1), CFG, np.ones(10))  # recomputation replaces
    assert cache.get(sha(1), CFG).features.shape == (10,)


def test_failures_are_reported_and_excluded_never_zero(cache: FeatureCache) -> None:
    cache.put(sha(1), CFG, np.arange(5.0))
    cache.put_failure(sha(2), CFG, "crop", "41 rod points < 500", {"rod_points": 41})
    cache.put(sha(4), CFG, np.arange(5.0) + 1)
    f = cache.get(sha(2), CFG)
    assert (f.ok, f.features, f.failed_stage, f.message, f.diagnostics) == (
        False, None, "crop", "41 rod points < 500", {"rod_points": 41})  # fmt: skip
    assert (sha(2), CFG) in cache  # computed: the extractor does not retry it
    assert cache.missing([sha(i) for i in range(5)], CFG) == [sha(0), sha(3)]
    m = cache.load_matrix([sha(i) for i in range(5)], CFG)
    assert m.sha256 == [sha(1), sha(4)] and m.X.shape == (2, 5) and m.X.dtype == np.float32
    assert m.failed == {sha(2): "crop: 41 rod points < 500"} and m.missing == [sha(0), sha(3)]
    assert [e.sha256 for e in cache.failures(CFG)] == [sha(2)] and cache.failures("other") == []
    s = cache.stats()
    assert (s.entries, s.ok, s.failed, s.per_config, s.failed_per_stage) == (3, 2, 1, {CFG: (2, 1)}, {"crop": 1})
    assert s.feature_bytes == 2 * 5 * 4 and s.file_bytes > 0
    assert cache.discard(sha(2), CFG) and not cache.discard(sha(2), CFG)
    assert cache.missing([sha(2)], CFG) == [sha(2)]


def test_bad_vectors_are_refused(cache: FeatureCache) -> None:
    for bad in (np.array([1.0, np.nan]), np.array([np.inf]), np.zeros((2, 2)), np.zeros(0), None, [1e39]):
        with pytest.raises(ValueError):
            cache.put(sha(1), CFG, bad)
    with pytest.raises(ValueError, match="sha256"):
        cache.put("abc", CFG, np.ones(3))
    assert cache.stats().entries == 0


def test_get_many_and_put_many(cache: FeatureCache) -> None:
    entries = [CacheEntry(sha(i), CFG, np.full(3, i, np.float32)) for i in range(1200)]  # > one IN (...) chunk
    assert cache.put_many(entries) == 1200
    got = cache.get_many([sha(i) for i in range(0, 1300, 2)], CFG)
    assert len(got) == 600 and all(got[sha(i)].features[0] == i for i in range(0, 1200, 2))
    with pytest.raises(ValueError):  # one bad entry: none of the batch is written
        cache.put_many([CacheEntry(sha("x"), CFG, np.ones(3)), CacheEntry(sha("y"), CFG, np.array([np.nan]))])
    assert (sha("x"), CFG) not in cache


def test_two_processes_write_concurrently(tmp_path: Path, child) -> None:
    root = tmp_path / "features"
    # overlapping ranges: keys 100..199 are written by both (same values: deterministic per key)
    a, b = child("cache", root, CFG, 0, 200), child("cache", root, CFG, 100, 200)
    a.go()
    b.go()
    done = a.finish() + b.finish()
    assert len(done) == 400
    with FeatureCache(root) as cache:
        assert cache.integrity_check() == "ok"
        s = cache.stats()
        n_failed = sum(i % 7 == 0 for i in range(300))
        assert (s.entries, s.failed) == (300, n_failed)
        m = cache.load_matrix([key(i) for i in range(300)], CFG)
        assert len(m.failed) == n_failed and m.missing == []
        for k, row in zip(m.sha256, m.X, strict=True):
            i = int(cache.get(k, CFG).diagnostics["i"])
            np.testing.assert_array_equal(row, vector(i))
        assert all(v.startswith("crop: too few rod points") for v in m.failed.values())


def test_training_arrays_join_labels_and_features(small, tmp_path: Path) -> None:
    store = small.store
    with FeatureCache(tmp_path / "features") as cache:
        for i in (0, 6):
            cache.put(store.get_scan(small.s[i]).sha256, CFG, np.full(4, i, np.float32))
        cache.put_failure(store.get_scan(small.s[1]).sha256, CFG, "registration", "fitness 0.1")
        cache.put(sha("not in this workspace"), CFG, np.ones(4))
        report = store.sync_from_cache(cache, CFG)
        assert (report.indexed, report.failed, report.not_in_workspace) == (2, 1, 1)
        assert set(store.features_indexed(CFG)) == {store.get_scan(small.s[i]).sha256 for i in (0, 6)}
        assert store.get_stage_status(small.s[1], CFG).failed_stage == "registration"
        assert small.s[1] in store.scan_ids("stage_failed")

        ta = store.training_arrays(CFG, cache)
    # s2 bad_scan, s3 failed (stage_status), s1 failed (cache -> synced), s0/s6 kept
    assert ta.scan_ids.tolist() == [small.s[0], small.s[6]]
    assert ta.X.tolist() == [[0.0] * 4, [6.0] * 4] and ta.y.tolist() == [90.0, 45.0]
    assert ta.groups.tolist() == ["f0", "f3"] and ta.directions.tolist() == ["tighten", "tighten"]
    assert ta.excluded == {}  # s1 already excluded by its stage status
    assert len(ta.training_set_id) == 16


def test_training_arrays_lists_missing_features(small, tmp_path: Path) -> None:
    with FeatureCache(tmp_path / "features") as cache:
        ta = small.store.training_arrays("another-config", cache)
    assert ta.X.shape[0] == 0 and set(ta.excluded) == {small.s[i] for i in (0, 1, 3, 6)}
    assert set(ta.excluded.values()) == {"features not computed"}


def test_sha256_file(tmp_path: Path) -> None:
    f = tmp_path / "scan.bin"
    data = np.random.default_rng(0).bytes(3_000_001)  # not a multiple of any buffer size
    f.write_bytes(data)
    assert sha256_file(f) == hashlib.sha256(data).hexdigest()
    (tmp_path / "empty").write_bytes(b"")
    assert sha256_file(tmp_path / "empty") == hashlib.sha256(b"").hexdigest()
    with pytest.raises(StoreError, match="nope.pcd: cannot hash"):
        sha256_file(tmp_path / "nope.pcd")


def test_store_imports_no_gui_torch_or_viser() -> None:
    code = (
        "import sys, cpd_viewer.store\n"
        "bad = {'torch', 'viser', 'cpd_viewer.gui', 'cpd_viewer.model', 'open3d'} & set(sys.modules)\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_sync_of_some_scans_mirrors_only_those(small, tmp_path: Path) -> None:
    store = small.store
    shas = [store.get_scan(i).sha256 for i in small.s]
    with FeatureCache(tmp_path / "features") as cache:
        cache.put(shas[4], CFG, np.ones(3))
        cache.put_failure(shas[6], CFG, "normals", "too few neighbours")
        cache.put(shas[7], CFG, np.ones(3))
        report = store.sync_from_cache(cache, CFG, sha256s=[shas[4], shas[6], sha("unknown")])
        assert (report.indexed, report.failed, report.not_in_workspace) == (1, 1, 0)
        assert set(store.features_indexed(CFG)) == {shas[4]}  # s7 is in the cache but was not asked for
        assert store.get_stage_status(small.s[6], CFG).failed_stage == "normals"
        assert store.get_stage_status(small.s[7], CFG) is None
        assert store.get_stage_status(small.s[3], CFG).failed_stage == "crop"  # no cache entry: kept
        # A re-run that fixed s6: the same call replaces its row, the index follows the cache.
        cache.put(shas[6], CFG, np.ones(3))
        store.sync_from_cache(cache, CFG, sha256s=[shas[6]])
        assert store.get_stage_status(small.s[6], CFG).ok
        assert set(store.features_indexed(CFG)) == {shas[4], shas[6]}
        store.sync_from_cache(cache, CFG)  # everything
        assert set(store.features_indexed(CFG)) == {shas[4], shas[6], shas[7]}
