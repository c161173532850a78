"""PCD: real files (ascii against loadtxt, the organized binary_compressed mug), writer read by Open3D,
organized round trips, PCL-style fields, and every encoding Open3D writes."""

from __future__ import annotations

import numpy as np
import pytest
from io_util import no_temp_left, o3d_points_colors, organized_grid, ref_read_ascii_pcd

from cpd_viewer import io as cio


@pytest.mark.parametrize("name", ["pcl_bunny.pcd", "pcl_bun0.pcd", "pcl_sac_plane_test.pcd"])
def test_ascii_pcd_matches_loadtxt(realdata, name):
    fields, table = ref_read_ascii_pcd(realdata / name)
    scan = cio.load_scan(realdata / name, units="mm")
    # TYPE F SIZE 4: the values are float32, as PCL reads them
    np.testing.assert_array_equal(scan.points, table[:, [fields.index(c) for c in "xyz"]].astype(np.float32))


def test_organized_mug_pcd(realdata):
    scan = cio.load_scan(realdata / "pcl_table_scene_mug_stereo_textured.pcd")
    assert scan.organized_shape == (480, 640)
    assert scan.n_points == 209_280 and scan.n_nonfinite == 97_920
    assert scan.pixel_index[:3].tolist() == [6538, 6539, 6540]
    assert scan.colors.dtype == np.uint8
    assert scan.colors.astype(np.int64).sum(axis=0).tolist() == [35454973, 35504128, 24300682]
    assert scan.colors[:2].tolist() == [[67, 67, 62], [68, 68, 66]]
    grid = scan.to_organized()
    assert grid.shape == (480, 640, 3) and int(np.isnan(grid[..., 0]).sum()) == 97_920


def test_write_pcd_binary_and_ascii_read_by_open3d(tmp_path, rng):
    o3d = pytest.importorskip("open3d")
    pts = rng.uniform(-300, 300, (200, 3))
    cols = rng.integers(0, 256, (200, 3), dtype=np.uint8)
    for binary in (True, False):
        out = cio.write_pcd(tmp_path / "a.pcd", pts, cols, binary=binary)
        pc = o3d.io.read_point_cloud(str(out))
        np.testing.assert_allclose(np.asarray(pc.points), pts.astype(np.float32), rtol=1e-6, atol=1e-4)
        np.testing.assert_array_equal(np.round(np.asarray(pc.colors) * 255).astype(np.uint8), cols)
    no_temp_left(tmp_path)


@pytest.mark.parametrize("binary", [True, False])
def test_pcd_organized_round_trip_with_nan_and_colours(tmp_path, rng, binary):
    grid, holes, cols = organized_grid(rng)
    inten = rng.uniform(0, 1, grid.shape[:2]).astype(np.float32)
    cio.write_pcd(tmp_path / "o.pcd", grid, cols, inten, binary=binary)
    s = cio.load_scan(tmp_path / "o.pcd", units="mm")
    assert s.format == f"pcd ({'binary' if binary else 'ascii'})"
    assert s.organized_shape == (6, 8)
    assert s.n_input == 48 and s.n_nonfinite == int(holes.sum())
    np.testing.assert_array_equal(s.pixel_index, np.flatnonzero(~holes.reshape(-1)))
    np.testing.assert_array_equal(s.to_organized(), np.where(holes[..., None], np.nan, grid.astype(np.float32)))
    np.testing.assert_array_equal(s.colors, cols.reshape(-1, 3)[s.pixel_index])
    np.testing.assert_array_equal(s.intensity, inten.reshape(-1)[s.pixel_index])


def test_pcd_pcl_style_fields_packed_float_rgb_count_and_padding(tmp_path):
    """PCL's PointXYZRGBNormal layout: packed float rgb, padding '_' fields, a COUNT 3 field."""
    rgb_bits = np.array([0x00FF8000, 0x000010FE], dtype="<u4")
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("_", "u1", (4,)), ("rgb", "<f4"),
                   ("n", "<f4", (3,)), ("_2", "u1", (4,))])  # fmt: skip
    rec = np.zeros(2, dt)
    rec["x"], rec["y"], rec["z"] = [1, 4], [2, 5], [3, 6]
    rec["rgb"] = rgb_bits.view("<f4")
    rec["n"] = [[0, 0, 1], [0, 1, 0]]
    head = ("VERSION 0.7\nFIELDS x y z _ rgb n _\nSIZE 4 4 4 1 4 4 1\nTYPE F F F U F F U\nCOUNT 1 1 1 4 1 3 4\n"
            "WIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\n")  # fmt: skip
    (tmp_path / "b.pcd").write_bytes((head + "DATA binary\n").encode() + rec.tobytes())
    s = cio.load_scan(tmp_path / "b.pcd", units="mm")
    np.testing.assert_array_equal(s.points, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(s.colors, [[255, 128, 0], [0, 16, 254]])
    # the same as ASCII with the packed float printed as a float (9 digits keep float32 bits)
    floats = " ".join(f"{v:.9g}" for v in rgb_bits.view("<f4"))
    f1, f2 = floats.split()
    body = f"1 2 3 0 0 0 0 {f1} 0 0 1 0 0 0 0\n4 5 6 0 0 0 0 {f2} 0 1 0 0 0 0 0\n"
    (tmp_path / "a.pcd").write_text(head + "DATA ascii\n" + body)
    s = cio.load_scan(tmp_path / "a.pcd", units="mm")
    np.testing.assert_array_equal(s.colors, [[255, 128, 0], [0, 16, 254]])
    # PCL's ASCII writer prints rgb as the uint32 integer
    body = f"1 2 3 0 0 0 0 {0x00FF8000} 0 0 1 0 0 0 0\n4 5 6 0 0 0 0 {0x000010FE} 0 1 0 0 0 0 0\n"
    (tmp_path / "i.pcd").write_text(head + "DATA ascii\n" + body)
    np.testing.assert_array_equal(cio.load_scan(tmp_path / "i.pcd").colors, [[255, 128, 0], [0, 16, 254]])


def test_pcd_written_by_open3d_all_encodings(tmp_path, rng):
    """Open3D writes ascii, binary and binary_compressed (LZF) PCD: an independent test of the reader."""
    o3d = pytest.importorskip("open3d")
    pts = rng.uniform(-0.2, 0.2, (5000, 3))
    pts[:2500] = np.round(pts[:2500], 2)  # repetitive values: LZF back references
    cols = rng.integers(0, 256, (5000, 3)).astype(np.float64) / 255
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc.colors = o3d.utility.Vector3dVector(cols)
    encodings = [(True, False, "ascii"), (False, False, "binary"), (False, True, "binary_compressed")]
    for ascii_, compressed, data in encodings:
        path = tmp_path / f"{data}.pcd"
        assert o3d.io.write_point_cloud(str(path), pc, write_ascii=ascii_, compressed=compressed)
        ref, ref_cols = o3d_points_colors(path)
        s = cio.load_scan(path)
        assert s.format == f"pcd ({data})" and s.units_in_file == "m"
        rtol = 1.2e-7 if ascii_ else 1e-12  # ascii: open3d keeps the double it parsed, we the declared float32
        np.testing.assert_allclose(s.points, ref * 1000, rtol=rtol, atol=1e-9)
        np.testing.assert_array_equal(s.colors, ref_cols)
