"""``load_scan``'s one pass over the points (``io._kernels``) against numpy: the float64 values,
the finite-row count and the bounding box, for every layout a reader hands over."""

from __future__ import annotations

import numpy as np
import pytest

from cpd_viewer import io as cio
from cpd_viewer.io._kernels import float64_finite_bounds
from cpd_viewer.io.units import extent


def _reference(points: np.ndarray) -> tuple[np.ndarray, int, np.ndarray, np.ndarray]:
    p64 = np.asarray(points, dtype=np.float64)
    ok = np.isfinite(p64).all(axis=1)
    if not ok.any():
        return p64, 0, np.full(3, np.inf), np.full(3, -np.inf)
    return p64, int(ok.sum()), p64[ok].min(axis=0), p64[ok].max(axis=0)


def _cases(rng) -> dict[str, np.ndarray]:
    base = rng.normal(0, 200, (1000, 3))
    holes = base.copy()
    holes[rng.choice(1000, 40, replace=False), rng.integers(0, 3, 40)] = np.nan
    holes[5] = (np.inf, 1.0, 2.0)
    holes[6] = (1.0, -np.inf, 2.0)
    huge = base.copy()
    huge[7] = (1.7e308, 1.7e308, 0.0)  # finite, but the row's sum overflows
    rec = np.zeros(1000, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("i", "<f4")])
    rec["x"], rec["y"], rec["z"] = holes.T.astype(np.float32)
    strided32 = np.lib.stride_tricks.as_strided(
        rec["x"], shape=(1000, 3), strides=(rec.dtype.itemsize, 4), writeable=False
    )
    return {
        "float64": base,
        "float64 with NaN/inf rows": holes,
        "float64 huge finite": huge,
        "float32": holes.astype(np.float32),
        "float32 strided record view (unaligned)": strided32,
        "float32 column slice": np.asfortranarray(holes.astype(np.float32))[:, :],
        "big-endian float32": holes.astype(">f4"),
        "int16": rng.integers(-3000, 3000, (1000, 3)).astype(np.int16),
        "all NaN": np.full((10, 3), np.nan),
        "one row": base[:1],
    }


@pytest.mark.parametrize("name", list(_cases(np.random.default_rng(0))))
def test_float64_finite_bounds_equals_numpy(name):
    points = _cases(np.random.default_rng(0))[name]
    got, n_ok, lo, hi = float64_finite_bounds(points)
    ref, n_ref, lo_ref, hi_ref = _reference(points)
    assert got.dtype == np.float64 and got.shape == points.shape
    np.testing.assert_array_equal(got, ref)  # NaN in the same places, every value bit for bit
    assert n_ok == n_ref
    np.testing.assert_array_equal(lo, lo_ref)
    np.testing.assert_array_equal(hi, hi_ref)
    if points.dtype == np.float64:
        assert got is points  # no copy of a float64 array


def test_float64_finite_bounds_rejects_other_shapes():
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        float64_finite_bounds(np.zeros((4, 2)))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("extra", [False, True])
def test_load_scan_values_and_units_unchanged(tmp_path, rng, dtype, extra):
    """A PLY read through the one pass: the same points, NaN count and unit reason as numpy gives."""
    pts = rng.uniform(-150, 150, (2000, 3)) + (0, 0, 600)
    pts[[3, 50, 700]] = np.nan
    kw = {"colors": rng.integers(0, 256, (2000, 3), dtype=np.uint8), "intensity": rng.random(2000)} if extra else {}
    cio.write_ply(tmp_path / "a.ply", pts, dtype=dtype, **kw)
    scan = cio.load_scan(tmp_path / "a.ply")
    keep = np.isfinite(pts).all(axis=1)
    expected = pts.astype(dtype).astype(np.float64)[keep]
    np.testing.assert_array_equal(scan.points, expected)
    assert scan.n_nonfinite == 3 and scan.points.flags.c_contiguous and scan.points.flags.writeable
    assert np.isfinite(scan.points).all()  # what Scan no longer re-checks for load_scan (finite_checked)
    assert scan.units_reason == f"auto: largest extent {extent(expected):.4g} (>= 10) -> millimetres"
    metres = cio.load_scan(tmp_path / "a.ply", units="m")
    np.testing.assert_array_equal(metres.points, expected * 1000.0)


def test_scan_checks_its_points_unless_the_reader_did():
    from cpd_viewer.scan import Scan

    bad = np.array([[0.0, 1.0, np.nan]])
    with pytest.raises(ValueError, match="NaN or inf"):
        Scan(bad)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        Scan(np.zeros((2, 2)), finite_checked=True)  # the flag skips only the finite test
    assert Scan(np.zeros((2, 3)), finite_checked=True).n_points == 2
