"""LAS / LAZ against laspy."""

from __future__ import annotations

import numpy as np
import pytest

from cpd_viewer import io as cio


def test_las_matches_laspy(realdata):
    laspy = pytest.importorskip("laspy")
    las = laspy.read(realdata / "laspy_simple.las")
    scan = cio.load_scan(realdata / "laspy_simple.las", units="mm")
    np.testing.assert_array_equal(scan.points, np.column_stack([las.x, las.y, las.z]))
    np.testing.assert_array_equal(scan.intensity, np.asarray(las.intensity, np.float32))
    red = np.asarray(las.red)
    expected = (red >> 8) if red.max() > 255 else red
    np.testing.assert_array_equal(scan.colors[:, 0], expected.astype(np.uint8))
    assert scan.meta["las_version"] == "1.2"


def test_laz_round_trip(tmp_path, realdata):
    laspy = pytest.importorskip("laspy")
    las = laspy.read(realdata / "laspy_simple.las")
    las.write(tmp_path / "s.laz")
    s = cio.load_scan(tmp_path / "s.laz", units="m")
    ref = cio.load_scan(realdata / "laspy_simple.las", units="m")
    assert s.format.startswith("laz 1.2")
    np.testing.assert_array_equal(s.points, ref.points)
    np.testing.assert_array_equal(s.colors, ref.colors)
