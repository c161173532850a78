"""PLY: real files against a manual parse, writer read by Open3D, round trips, hand-written variants."""

from __future__ import annotations

import numpy as np
import pytest
from io_util import no_temp_left, ref_read_ply_vertices

from cpd_viewer import io as cio


@pytest.mark.parametrize("name", ["small_gicp_source.ply", "small_gicp_target.ply", "plyfile_tet.ply"])
def test_ply_matches_manual_parse(realdata, name):
    v = ref_read_ply_vertices(realdata / name)
    scan = cio.load_scan(realdata / name, units="mm")
    np.testing.assert_array_equal(scan.points, np.column_stack([v["x"], v["y"], v["z"]]).astype(np.float64))
    if "scalar_intensity" in v.dtype.names:
        np.testing.assert_array_equal(scan.intensity, v["scalar_intensity"])
        expected = {"small_gicp_source.ply": (0.0, 187.0), "small_gicp_target.ply": (0.0, 215.0)}[name]
        assert (scan.intensity.min(), scan.intensity.max()) == expected


def test_write_ply_binary_read_by_open3d(tmp_path, rng):
    o3d = pytest.importorskip("open3d")
    pts = rng.uniform(-300, 300, (500, 3))
    cols = rng.integers(0, 256, (500, 3), dtype=np.uint8)
    for dtype in (np.float32, np.float64):
        out = cio.write_ply(tmp_path / "a.ply", pts, cols, rng.random(500), dtype=dtype)
        pc = o3d.io.read_point_cloud(str(out))
        np.testing.assert_allclose(np.asarray(pc.points), pts.astype(dtype), rtol=0, atol=1e-4)
        np.testing.assert_array_equal(np.round(np.asarray(pc.colors) * 255).astype(np.uint8), cols)
    no_temp_left(tmp_path)


@pytest.mark.parametrize("binary", [True, False])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_ply_round_trip(tmp_path, rng, binary, dtype):
    pts = rng.uniform(-200, 200, (300, 3)) + (0, 0, 600)
    cols = rng.integers(0, 256, (300, 3), dtype=np.uint8)
    inten = rng.uniform(0, 4000, 300).astype(np.float32)
    cio.write_ply(tmp_path / "r.ply", pts, cols, inten, binary=binary, dtype=dtype)
    s = cio.load_scan(tmp_path / "r.ply", units="mm")
    assert s.format == ("ply (binary_little_endian)" if binary else "ply (ascii)")
    np.testing.assert_array_equal(s.points, pts.astype(dtype).astype(np.float64))
    np.testing.assert_array_equal(s.colors, cols)
    np.testing.assert_array_equal(s.intensity, inten)
    no_temp_left(tmp_path)


def test_ply_big_endian_int_coords_float_colours_and_leading_element(tmp_path):
    # Hand-written: a fixed-size element before the vertices, int16 x/y/z, float colours, big endian.
    dtype = [("x", ">i2"), ("y", ">i2"), ("z", ">i2"), ("red", ">f4"), ("green", ">f4"), ("blue", ">f4")]
    v = np.array([(1, -2, 3, 1.0, 0.5, 0.0), (400, 500, -600, 0.0, 1.0, 0.25)], dtype=dtype)
    cam = np.array([(7.0,)], dtype=[("f", ">f8")])
    header = (
        "ply\nformat binary_big_endian 1.0\nelement camera 1\nproperty double f\nelement vertex 2\n"
        "property short x\nproperty short y\nproperty short z\nproperty float red\nproperty float green\n"
        "property float blue\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n"
    )
    (tmp_path / "be.ply").write_bytes(header.encode() + cam.tobytes() + v.tobytes())
    s = cio.load_scan(tmp_path / "be.ply", units="mm")
    assert s.format == "ply (binary_big_endian)"
    np.testing.assert_array_equal(s.points, [[1, -2, 3], [400, 500, -600]])
    np.testing.assert_array_equal(s.colors, [[255, 128, 0], [0, 255, 64]])


def test_ply_nan_points_dropped_and_counted(tmp_path):
    pts = np.array([[0.0, 0, 0], [np.nan, 1, 1], [1, np.inf, 1], [100, 100, 100]])
    cio.write_ply(tmp_path / "n.ply", pts, intensity=[1, 2, 3, 4])
    s = cio.load_scan(tmp_path / "n.ply")
    assert (s.n_input, s.n_nonfinite, s.n_points) == (4, 2, 2)
    np.testing.assert_array_equal(s.intensity, [1, 4])
