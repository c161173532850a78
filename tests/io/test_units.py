"""Units: millimetres inside; the file's unit given or inferred from the extent, with the reason."""

from __future__ import annotations

import numpy as np
import pytest

from cpd_viewer import io as cio


def test_units_auto_detects_metres(realdata):
    scan = cio.load_scan(realdata / "pcl_bunny.pcd")
    assert scan.units_in_file == "m" and scan.scale_to_mm == 1000.0
    assert scan.units_reason == "auto: largest extent 0.1535 (< 10) -> metres"
    np.testing.assert_allclose(scan.bounds()[1], [59.562, 184.5, 57.803])
    mug = cio.load_scan(realdata / "pcl_table_scene_mug_stereo_textured.pcd")
    assert mug.units_in_file == "m" and "1.903 (< 10) -> metres" in mug.units_reason


def test_units_auto_detects_millimetres(tmp_path, rng):
    pts = rng.uniform(-150, 150, (1000, 3)) + (0, 0, 600)  # a fastener scan: ~300 mm across
    cio.write_ply(tmp_path / "mm.ply", pts)
    scan = cio.load_scan(tmp_path / "mm.ply")
    assert scan.units_in_file == "mm" and scan.scale_to_mm == 1.0
    assert scan.units_reason.startswith("auto: largest extent 29") and scan.units_reason.endswith("-> millimetres")
    np.testing.assert_allclose(scan.points, pts.astype(np.float32), rtol=0, atol=0)


def test_units_given_and_large_metre_files(realdata, tmp_path):
    # A 58 m LiDAR scan looks like 58 mm to the extent rule: auto says mm (and says why); --units m fixes it.
    auto = cio.load_scan(realdata / "small_gicp_source.ply")
    assert auto.units_in_file == "mm" and "58.51 (>= 10) -> millimetres" in auto.units_reason
    given = cio.load_scan(realdata / "small_gicp_source.ply", units="m")
    np.testing.assert_allclose(given.points, auto.points * 1000)
    pts = np.array([[0.0, 0, 0], [1, 2, 3]])
    cio.write_ply(tmp_path / "u.ply", pts, dtype=np.float64)
    for unit, scale in [("mm", 1.0), ("cm", 10.0), ("m", 1000.0), ("um", 1e-3)]:
        s = cio.load_scan(tmp_path / "u.ply", units=unit)
        assert (s.units_in_file, s.scale_to_mm, s.units_reason) == (unit, scale, f"given: {unit}")
        np.testing.assert_allclose(s.points, pts * scale)
    with pytest.raises(ValueError, match="units"):
        cio.load_scan(tmp_path / "u.ply", units="furlong")
