"""Scan I/O (``cpd_viewer.io``): every real file, every writer/reader pair, every bad-input case.

Expected values come from independent readers (open3d, laspy, the small numpy parsers below) and
are also pinned as literals, so a regression in either shows.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cpd_viewer import io as cio
from cpd_viewer.atomic import atomic_write
from cpd_viewer.cli import COMMANDS
from cpd_viewer.errors import ScanLoadError
from cpd_viewer.scan import Scan

REPO = Path(__file__).resolve().parent.parent


def _no_temp_left(d: Path) -> None:
    assert not [p.name for p in d.iterdir() if p.name.endswith(".tmp")]


# ---------------------------------------------------------------------------------------------
# independent reference readers (deliberately simple; not cpd_viewer code)
# ---------------------------------------------------------------------------------------------

_PLY_NP = {"float": "f4", "double": "f8", "uchar": "u1", "int": "i4", "ushort": "u2", "short": "i2", "uint": "u4"}


def ref_read_ply_vertices(path: Path) -> np.ndarray:
    """Structured vertex array of a PLY whose first element is 'vertex' (scalar properties only)."""
    blob = path.read_bytes()
    end = blob.index(b"end_header") + len(b"end_header\n")
    header = blob[:end].decode().splitlines()
    fmt = header[1].split()[1]
    n, props = 0, []
    for line in header:
        w = line.split()
        if w[:2] == ["element", "vertex"]:
            n = int(w[2])
        elif w[0] == "element":
            break
        elif w[0] == "property" and n:
            props.append((w[2], _PLY_NP[w[1]]))
    if fmt == "ascii":
        rows = np.loadtxt(blob[end:].decode().splitlines()[:n], ndmin=2)
        out = np.empty(n, dtype=[(name, t) for name, t in props])
        for k, (name, _) in enumerate(props):
            out[name] = rows[:, k]
        return out
    e = "<" if fmt == "binary_little_endian" else ">"
    return np.frombuffer(blob, dtype=[(name, e + t) for name, t in props], count=n, offset=end)


def ref_read_ascii_pcd(path: Path) -> tuple[list[str], np.ndarray]:
    lines = path.read_text().splitlines()
    i = next(k for k, line in enumerate(lines) if line.startswith("DATA"))
    fields = next(line.split()[1:] for line in lines if line.startswith("FIELDS"))
    return fields, np.loadtxt(lines[i + 1 :], ndmin=2)


def o3d_points_colors(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    o3d = pytest.importorskip("open3d")
    pc = o3d.io.read_point_cloud(str(path), remove_nan_points=False, remove_infinite_points=False)
    cols = np.round(np.asarray(pc.colors) * 255).astype(np.uint8) if pc.has_colors() else None
    return np.asarray(pc.points), cols


# ---------------------------------------------------------------------------------------------
# every file in ../shared/realdata (metres): counts, NaN counts, bounds
# ---------------------------------------------------------------------------------------------

# file: (format, n_input, n_nonfinite, organized, colours, intensity, bounds min (file units), max)
REAL = {
    "pcl_bunny.pcd": ("pcd (ascii)", 397, 0, None, False, False,
                      (-0.093938, 0.03742, -0.055026), (0.059562, 0.1845, 0.057803)),
    # The realdata README calls bun0 "binary"; the file itself is 'DATA ascii' (v0.7, x y z + normals).
    "pcl_bun0.pcd": ("pcd (ascii)", 397, 0, None, False, False,
                     (-0.093938, 0.03742, -0.055026), (0.059562, 0.1845, 0.057803)),
    "pcl_sac_plane_test.pcd": ("pcd (ascii)", 3283, 0, None, False, False,
                               (0.66655, -0.57868, -0.3425), (1.4515001, 0.44656, 0.3026)),
    "pcl_table_scene_mug_stereo_textured.pcd": ("pcd (binary_compressed)", 307200, 97920, (480, 640), True, False,
                                                (-0.45643, -0.51074, 0.69001), (0.71518, 0.17923, 2.5927)),
    "small_gicp_source.ply": ("ply (binary_little_endian)", 69792, 0, None, False, True,
                              (-23.75902, -52.001141, -3.02129), (18.479933, 6.507869, 9.172805)),
    "small_gicp_target.ply": ("ply (binary_little_endian)", 69088, 0, None, False, True,
                              (-23.337479, -74.68161, -2.957336), (19.024696, 8.91951, 10.795936)),
    "laspy_simple.las": ("las 1.2 (point format 3)", 1065, 0, None, True, True,
                         (635619.85, 848899.70, 406.59), (638982.55, 853535.43, 586.38)),
    "plyfile_tet.ply": ("ply (ascii)", 4, 0, None, False, False, (0, 0, 0), (1, 1, 1)),
}  # fmt: skip
NOT_SCANS = {"README.md", "small_gicp_T_target_source.txt"}


def test_every_realdata_file_is_covered(realdata):
    assert {p.name for p in realdata.iterdir()} == set(REAL) | NOT_SCANS


@pytest.mark.parametrize("name", sorted(REAL))
def test_realdata_counts_and_bounds(realdata, name):
    fmt, n_input, n_nan, organized, has_rgb, has_i, lo, hi = REAL[name]
    scan = cio.load_scan(realdata / name, units="m")  # every file there is in metres
    assert scan.format == fmt
    assert scan.n_input == n_input
    assert scan.n_nonfinite == n_nan
    assert scan.n_points == n_input - n_nan
    assert scan.organized_shape == organized
    assert (scan.colors is not None) == has_rgb
    assert (scan.intensity is not None) == has_i
    assert scan.points.dtype == np.float64 and scan.points.flags.c_contiguous
    assert scan.scale_to_mm == 1000.0 and scan.units_reason == "given: m"
    lo_mm, hi_mm = scan.bounds()
    np.testing.assert_allclose(lo_mm, np.array(lo) * 1000, atol=2e-3)  # 2 um: float32 file values
    np.testing.assert_allclose(hi_mm, np.array(hi) * 1000, atol=2e-3)


@pytest.mark.parametrize(
    "name", ["pcl_bunny.pcd", "pcl_bun0.pcd", "pcl_sac_plane_test.pcd", "pcl_table_scene_mug_stereo_textured.pcd",
             "small_gicp_source.ply", "small_gicp_target.ply", "plyfile_tet.ply"]
)  # fmt: skip
def test_realdata_matches_open3d(realdata, name):
    ref, ref_cols = o3d_points_colors(realdata / name)
    finite = np.isfinite(ref).all(axis=1)
    scan = cio.load_scan(realdata / name, units="m")
    assert scan.n_input == len(ref) and scan.n_nonfinite == int((~finite).sum())
    # open3d parses ASCII floats as double; we keep the declared float32 (as PCL does): 1 float32 ulp
    np.testing.assert_allclose(scan.points, ref[finite] * 1000, rtol=1.2e-7, atol=1e-9)
    if ref_cols is not None:
        np.testing.assert_array_equal(scan.colors, ref_cols[finite])
    if scan.is_organized:
        np.testing.assert_array_equal(scan.pixel_index, np.flatnonzero(finite))


@pytest.mark.parametrize("name", ["pcl_bunny.pcd", "pcl_bun0.pcd", "pcl_sac_plane_test.pcd"])
def test_ascii_pcd_matches_loadtxt(realdata, name):
    fields, table = ref_read_ascii_pcd(realdata / name)
    scan = cio.load_scan(realdata / name, units="mm")
    # TYPE F SIZE 4: the values are float32, as PCL reads them
    np.testing.assert_array_equal(scan.points, table[:, [fields.index(c) for c in "xyz"]].astype(np.float32))


@pytest.mark.parametrize("name", ["small_gicp_source.ply", "small_gicp_target.ply", "plyfile_tet.ply"])
def test_ply_matches_manual_parse(realdata, name):
    v = ref_read_ply_vertices(realdata / name)
    scan = cio.load_scan(realdata / name, units="mm")
    np.testing.assert_array_equal(scan.points, np.column_stack([v["x"], v["y"], v["z"]]).astype(np.float64))
    if "scalar_intensity" in v.dtype.names:
        np.testing.assert_array_equal(scan.intensity, v["scalar_intensity"])
        expected = {"small_gicp_source.ply": (0.0, 187.0), "small_gicp_target.ply": (0.0, 215.0)}[name]
        assert (scan.intensity.min(), scan.intensity.max()) == expected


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


# ---------------------------------------------------------------------------------------------
# units
# ---------------------------------------------------------------------------------------------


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


# ---------------------------------------------------------------------------------------------
# writers: atomic, readable by open3d, round trips through load_scan
# ---------------------------------------------------------------------------------------------


def test_write_ply_binary_read_by_open3d(tmp_path, rng):
    o3d = pytest.importorskip("open3d")
    pts = rng.uniform(-300, 300, (500, 3))
    cols = rng.integers(0, 256, (500, 3), dtype=np.uint8)
    for dtype in (np.float32, np.float64):
        out = cio.write_ply(tmp_path / "a.ply", pts, cols, rng.random(500), dtype=dtype)
        pc = o3d.io.read_point_cloud(str(out))
        np.testing.assert_allclose(np.asarray(pc.points), pts.astype(dtype), rtol=0, atol=1e-4)
        np.testing.assert_array_equal(np.round(np.asarray(pc.colors) * 255).astype(np.uint8), cols)
    _no_temp_left(tmp_path)


def test_write_pcd_binary_and_ascii_read_by_open3d(tmp_path, rng):
    o3d = pytest.importorskip("open3d")
    pts = rng.uniform(-300, 300, (200, 3))
    cols = rng.integers(0, 256, (200, 3), dtype=np.uint8)
    for binary in (True, False):
        out = cio.write_pcd(tmp_path / "a.pcd", pts, cols, binary=binary)
        pc = o3d.io.read_point_cloud(str(out))
        np.testing.assert_allclose(np.asarray(pc.points), pts.astype(np.float32), rtol=1e-6, atol=1e-4)
        np.testing.assert_array_equal(np.round(np.asarray(pc.colors) * 255).astype(np.uint8), cols)
    _no_temp_left(tmp_path)


def test_writer_is_atomic_on_error(tmp_path):
    target = tmp_path / "keep.ply"
    target.write_bytes(b"old")
    with pytest.raises(ValueError):
        cio.write_ply(target, np.zeros((3, 3)), colors=np.zeros((2, 3), np.uint8))
    assert target.read_bytes() == b"old"

    class Boom(Exception):
        pass

    with pytest.raises(Boom):
        with atomic_write(target) as f:
            f.write(b"partial")
            raise Boom
    assert target.read_bytes() == b"old"
    _no_temp_left(tmp_path)


def test_write_npy_atomic(tmp_path):
    grid = np.full((4, 5, 3), np.nan)
    grid[1, 2] = (1, 2, 3)
    out = cio.write_npy(tmp_path / "g.npy", grid)
    np.testing.assert_array_equal(np.load(out), grid)
    assert os.stat(out).st_mode & 0o044  # not mkstemp's private 0600
    _no_temp_left(tmp_path)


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
    _no_temp_left(tmp_path)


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


def _organized_grid(rng, h=6, w=8):
    grid = rng.uniform(-100, 100, (h, w, 3)) + (0, 0, 600)
    holes = rng.random((h, w)) < 0.3
    grid[holes] = np.nan
    cols = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    cols[holes] = 0
    return grid, holes, cols


@pytest.mark.parametrize("binary", [True, False])
def test_pcd_organized_round_trip_with_nan_and_colours(tmp_path, rng, binary):
    grid, holes, cols = _organized_grid(rng)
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


def test_lzf_decompress_known_streams():
    assert cio.lzf_decompress(b"\x02abc", 3) == b"abc"
    # literal 'ab', then a back reference of length 7 at distance 2 (overlapping: 'abababa')
    assert cio.lzf_decompress(b"\x01ab" + bytes([(5 << 5) | 0, 1]), 9) == b"ababababa"
    # long back reference: length 7 + 2 + 10 = 19 of the byte just written
    assert cio.lzf_decompress(b"\x00z" + bytes([7 << 5, 10, 0]), 20) == b"z" * 20
    for bad, n in [(b"\x05ab", 6), (b"\x00a" + bytes([1 << 5, 5]), 4), (b"\x02abc", 4), (b"\x02abc", 2)]:
        with pytest.raises(ValueError):
            cio.lzf_decompress(bad, n)


def test_npy_and_npz_round_trips(tmp_path, rng):
    pts = rng.uniform(-100, 100, (50, 3))
    cio.write_npy(tmp_path / "p.npy", pts)
    s = cio.load_scan(tmp_path / "p.npy")
    assert s.format == "npy" and not s.is_organized
    np.testing.assert_array_equal(s.points, pts)

    grid, holes, cols = _organized_grid(rng)
    cio.write_npy(tmp_path / "g.npy", grid)
    s = cio.load_scan(tmp_path / "g.npy")
    assert s.format == "npy (organized)" and s.organized_shape == (6, 8)
    np.testing.assert_array_equal(s.to_organized(), grid)
    assert s.n_nonfinite == int(holes.sum())

    cio.write_npz(tmp_path / "g.npz", points=grid, colors=cols)
    s = cio.load_scan(tmp_path / "g.npz")
    assert s.format == "npz (organized)"
    np.testing.assert_array_equal(s.to_organized(), grid)
    np.testing.assert_array_equal(s.colors, cols.reshape(-1, 3)[s.pixel_index])

    np.savez_compressed(tmp_path / "c.npz", points=pts, intensity=np.arange(50.0))
    s = cio.load_scan(tmp_path / "c.npz")
    np.testing.assert_array_equal(s.points, pts)
    np.testing.assert_array_equal(s.intensity, np.arange(50.0))

    np.savez(tmp_path / "anon.npz", pts.astype(np.float32), np.arange(4))  # no 'points' key: first (N, 3)
    s = cio.load_scan(tmp_path / "anon.npz")
    np.testing.assert_array_equal(s.points, pts.astype(np.float32))

    np.save(tmp_path / "f.npy", np.asfortranarray(pts))
    np.testing.assert_array_equal(cio.load_scan(tmp_path / "f.npy").points, pts)


@pytest.mark.parametrize("suffix", [".ply", ".pcd", ".npy", ".npz"])
def test_save_scan_round_trip_organized(tmp_path, rng, suffix):
    grid, holes, cols = _organized_grid(rng)
    scan = Scan.from_organized(grid, colors=cols.reshape(-1, 3)[~holes.reshape(-1)])
    out = cio.save_scan(tmp_path / f"s{suffix}", scan)
    back = cio.load_scan(out, units="mm")
    tol = 1e-4 if suffix in (".ply", ".pcd") else 0  # float32 on disk
    np.testing.assert_allclose(back.points, scan.points, rtol=0, atol=tol)
    if suffix == ".ply":
        assert not back.is_organized  # PLY is unorganized: the points only
    else:
        assert back.organized_shape == (6, 8)
        np.testing.assert_array_equal(back.pixel_index, scan.pixel_index)
    if suffix != ".npy":
        np.testing.assert_array_equal(back.colors, scan.colors)
    _no_temp_left(tmp_path)


def test_save_scan_unorganized_and_bad_suffix(tmp_path, rng):
    scan = Scan(points=rng.uniform(0, 100, (20, 3)), intensity=rng.random(20).astype(np.float32))
    for suffix in (".ply", ".pcd", ".npz"):
        back = cio.load_scan(cio.save_scan(tmp_path / f"u{suffix}", scan), units="mm")
        np.testing.assert_allclose(back.points, scan.points, atol=1e-4)
        np.testing.assert_allclose(back.intensity, scan.intensity)
    with pytest.raises(ValueError, match="cannot write"):
        cio.save_scan(tmp_path / "u.obj", scan)


def test_text_formats(tmp_path):
    (tmp_path / "a.xyz").write_text("# comment\n1 2 3\n\n4 5 6  # trailing comment\n7\t8\t9\n")
    s = cio.load_scan(tmp_path / "a.xyz", units="mm")
    np.testing.assert_array_equal(s.points, [[1, 2, 3], [4, 5, 6], [7, 8, 9]])
    assert s.format == "xyz" and s.colors is None

    (tmp_path / "b.csv").write_text("X,Y,Z,R,G,B,Intensity\n1,2,3,255,0,10,0.5\n4,5,6,0,128,255,0.25\n")
    s = cio.load_scan(tmp_path / "b.csv", units="mm")
    np.testing.assert_array_equal(s.points, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(s.colors, [[255, 0, 10], [0, 128, 255]])
    np.testing.assert_array_equal(s.intensity, np.float32([0.5, 0.25]))

    (tmp_path / "c.txt").write_text("intensity y x z\n9 0.1 0.2 0.3\n8 0.4 0.5 nan\n")  # any column order
    s = cio.load_scan(tmp_path / "c.txt")
    assert (s.n_input, s.n_nonfinite, s.units_in_file) == (2, 1, "m")
    np.testing.assert_allclose(s.points, [[200, 100, 300]])
    np.testing.assert_array_equal(s.intensity, [9])

    (tmp_path / "d.txt").write_text("1 2 3 0.1 0.2 0.3\n4 5 6 0.1 0.2 0.3\n")  # headerless: x y z + unknown
    s = cio.load_scan(tmp_path / "d.txt", units="mm")
    assert s.meta["ignored_columns"] == 3 and s.colors is None


def test_laz_round_trip(tmp_path, realdata):
    laspy = pytest.importorskip("laspy")
    las = laspy.read(realdata / "laspy_simple.las")
    las.write(tmp_path / "s.laz")
    s = cio.load_scan(tmp_path / "s.laz", units="m")
    ref = cio.load_scan(realdata / "laspy_simple.las", units="m")
    assert s.format.startswith("laz 1.2")
    np.testing.assert_array_equal(s.points, ref.points)
    np.testing.assert_array_equal(s.colors, ref.colors)


# ---------------------------------------------------------------------------------------------
# bad input: one line naming the file, and `cpd-viewer info` exits 1 without a traceback
# ---------------------------------------------------------------------------------------------


def _ply(n: int, body: bytes = b"", props: str = "property float x\nproperty float y\nproperty float z\n",
         fmt: str = "binary_little_endian") -> bytes:  # fmt: skip
    return f"ply\nformat {fmt} 1.0\nelement vertex {n}\n{props}end_header\n".encode() + body


def _pcd(n: int, data: str, body: bytes, w: int | None = None, h: int = 1) -> bytes:
    w = n if w is None else w
    return (
        f"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {w}\nHEIGHT {h}\n"
        f"POINTS {n}\nDATA {data}\n"
    ).encode() + body


def _compressed_mug_corrupted(tmp_path: Path, realdata: Path) -> bytes:
    blob = bytearray((realdata / "pcl_table_scene_mug_stereo_textured.pcd").read_bytes())
    i = blob.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n") + 8
    blob[i : i + 64] = b"\xff" * 64  # back references before the start of the output
    return bytes(blob)


def _laz_without_backend_setup(tmp_path: Path, realdata: Path) -> Path:
    laspy = pytest.importorskip("laspy")
    laspy.read(realdata / "laspy_simple.las").write(tmp_path / "x.laz")
    return tmp_path / "x.laz"


xyz12 = np.arange(12, dtype="<f4").tobytes()
BAD: dict[str, tuple[str, object, str]] = {
    # case: (file name, content (bytes, or a callable(tmp_path, realdata) -> bytes), message fragment)
    "missing": ("nope.ply", None, "no such file"),
    "directory": ("adir.ply", "DIR", "is a directory"),
    "unknown_suffix": ("scan.obj", b"v 1 2 3\n", "unknown scan format '.obj'"),
    "ply_no_magic": ("m.ply", b"plx\nformat ascii 1.0\n", "not a PLY file"),
    "ply_garbled_header": ("g.ply", _ply(1, props="property floot x\n"), "garbled PLY header line 4"),
    "ply_no_end_header": ("e.ply", b"ply\nformat ascii 1.0\nelement vertex 1\n", "no 'end_header'"),
    "ply_no_xyz": ("n.ply", _ply(1, b"\0" * 8, props="property float a\nproperty float b\n"), "no x/y/z"),
    "ply_truncated": ("t.ply", _ply(10, xyz12[:30]), "truncated"),
    "ply_huge_count": ("h.ply", _ply(10**12, xyz12), "truncated: the header promises 1,000,000,000,000 vertices"),
    "ply_ascii_text": ("a.ply", _ply(3, b"1 2 3\n4 five 6\n7 8 9\n", fmt="ascii"), "line 9: 'five' is not a number"),
    "ply_ascii_short": ("s.ply", _ply(5, b"1 2 3\n", fmt="ascii"), "the file has only 1 data line"),
    "ply_empty": ("z.ply", _ply(0), "no points (empty cloud)"),
    "pcd_no_data": ("d.pcd", b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\nPOINTS 1\n", "no DATA line"),
    "pcd_garbage": ("x.pcd", b"\x89PNG\r\n\x1a\n\0\0\0\rIHDR", "not a PCD header (line 1"),
    "pcd_no_xyz": ("f.pcd", b"FIELDS a b\nSIZE 4 4\nTYPE F F\nWIDTH 1\nPOINTS 1\nDATA ascii\n1 2\n", "no x/y/z fields"),
    "pcd_bad_dims": ("w.pcd", _pcd(5, "ascii", b"", w=2, h=2), "WIDTH x HEIGHT = 2 x 2 but POINTS 5"),
    "pcd_truncated": ("t.pcd", _pcd(4, "binary", xyz12[:20]), "truncated"),
    "pcd_huge_count": ("h.pcd", _pcd(10**12, "binary", xyz12), "truncated: the header promises 1,000,000,000,000"),
    "pcd_huge_compressed": ("hc.pcd", _pcd(10**8, "binary_compressed",
                                           np.array([4, 12 * 10**8], "<u4").tobytes() + b"\x02abc"),
                            "100,000,000 points cannot come from 4 compressed bytes"),  # fmt: skip
    "pcd_compressed_size_mismatch": ("cs.pcd", _pcd(2, "binary_compressed",
                                                    np.array([4, 12], "<u4").tobytes() + b"\x02abc"),
                                     "block decompresses to 12 bytes, the header needs 24"),  # fmt: skip
    "pcd_truncated_compressed": ("tc.pcd", _pcd(1, "binary_compressed", np.array([50, 12], "<u4").tobytes() + b"\0"),
                                 "truncated"),  # fmt: skip
    "pcd_corrupt_compressed": ("c.pcd", _compressed_mug_corrupted, "corrupt compressed PCD data"),
    "pcd_ascii_text": ("a.pcd", _pcd(2, "ascii", b"1 2 3\n4 5 x\n"), "line 11: 'x' is not a number"),
    "pcd_all_nan": ("nan.pcd", _pcd(2, "ascii", b"nan nan nan\nnan 1 2\n"), "all 2 points are NaN/inf"),
    "pcd_empty": ("z.pcd", _pcd(0, "binary", b""), "no points (empty cloud)"),
    "xyz_empty": ("e.xyz", b"# nothing here\n\n", "no points"),
    "csv_text_in_numbers": ("t.csv", b"x,y,z\n1,2,3\n4,5,6\n7,8,abc\n", "line 4: 'abc' is not a number"),
    "csv_ragged": ("r.csv", b"1,2,3\n4,5\n", "line 2: expected 3 values, found 2"),
    "csv_header_without_xyz": ("h.csv", b"a,b,c\n1,2,3\n", "no x/y/z columns"),
    "xyz_binary": ("b.xyz", b"\0\1\2\3" * 10, "binary data in a text point file"),
    "npy_garbage": ("g.npy", b"this is not numpy", "not a valid .npy array"),
    "npy_truncated": ("t.npy", lambda tp, rd: _npy_bytes(np.zeros((100, 3)))[:-8], "truncated"),
    "npy_huge_shape": ("h.npy", lambda tp, rd: _npy_bytes(np.zeros((1, 3))).replace(b"(1, 3)", b"(10000000000, 3)"),
                       "truncated"),  # fmt: skip
    "npy_wrong_shape": ("s.npy", lambda tp, rd: _npy_bytes(np.zeros((10, 4))), "has shape (10, 4)"),
    "npy_object": ("o.npy", lambda tp, rd: _npy_bytes(np.array([{}], dtype=object), pickle=True), "pickle"),
    "npy_all_nan": ("nan.npy", lambda tp, rd: _npy_bytes(np.full((2, 2, 3), np.nan)), "all 4 points are NaN/inf"),
    "npz_not_zip": ("n.npz", b"PK garbage", "not a valid .npz"),
    "npz_no_points": ("p.npz", lambda tp, rd: _npz_bytes(tp, labels=np.arange(5)), "no 'points' array"),
    "las_truncated": ("t.las", lambda tp, rd: (rd / "laspy_simple.las").read_bytes()[:20000], "truncated"),
    "las_garbage": ("g.las", b"LASF" + b"\0" * 50, "cannot read LAS/LAZ"),
    "laz_no_backend": ("x.laz", "LAZ_NO_BACKEND", "no LAZ backend"),
}


def _npy_bytes(arr: np.ndarray, pickle: bool = False) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=pickle)
    return buf.getvalue()


def _npz_bytes(tmp_path: Path, **arrays) -> bytes:
    p = tmp_path / "_tmp_src.npz"
    np.savez(p, **arrays)
    return p.read_bytes()


def _make_bad(case: str, tmp_path: Path, realdata: Path) -> Path:
    name, content, _ = BAD[case]
    path = tmp_path / name
    if content == "DIR":
        path.mkdir()
    elif content == "LAZ_NO_BACKEND":
        path = _laz_without_backend_setup(tmp_path, realdata)
    elif callable(content):
        path.write_bytes(content(tmp_path, realdata))
    elif content is not None:
        path.write_bytes(content)
    return path


@pytest.fixture
def no_laz_backend(monkeypatch):
    laspy = pytest.importorskip("laspy")
    monkeypatch.setattr(laspy.LazBackend, "detect_available", staticmethod(lambda: ()))


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_one_line_error(case, tmp_path, realdata, request):
    path = _make_bad(case, tmp_path, realdata)
    if case == "laz_no_backend":
        request.getfixturevalue("no_laz_backend")
    with pytest.raises(ScanLoadError) as info:
        cio.load_scan(path)
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith(f"{path}: ")
    assert BAD[case][2] in msg, msg


@pytest.mark.parametrize("case", ["ply_huge_count", "pcd_huge_count", "pcd_huge_compressed", "npy_huge_shape"])
def test_huge_header_count_allocates_nothing(case, tmp_path, realdata):
    import tracemalloc

    path = _make_bad(case, tmp_path, realdata)
    tracemalloc.start()
    try:
        with pytest.raises(ScanLoadError):
            cio.load_scan(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 4 << 20, f"{peak:,} bytes allocated"  # numpy reports its buffers to tracemalloc


_ALL_COMMANDS_IMPORTABLE = all(importlib.util.find_spec(f"cpd_viewer.commands.{c}") for c in COMMANDS)
# While sibling subcommands are still being written, cli.main() cannot import them all; then the
# same main() runs with only 'info' registered (identical error handling, same run()).
_CLI_ONLY_INFO = "import cpd_viewer.cli as cli; cli.COMMANDS = ('info',); sys.exit(cli.main(sys.argv[1:]))"
_CLI_MODULE = "import runpy; runpy.run_module('cpd_viewer', run_name='__main__')"


def run_info(*args: str, pre: str = "") -> subprocess.CompletedProcess:
    if not pre and _ALL_COMMANDS_IMPORTABLE:
        cmd = [sys.executable, "-m", "cpd_viewer", "info", *args]
    else:
        body = _CLI_MODULE if _ALL_COMMANDS_IMPORTABLE else _CLI_ONLY_INFO
        cmd = [sys.executable, "-c", f"import sys\n{pre}\n{body}", "info", *args]
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=120)


_NO_BACKEND = "import laspy; laspy.LazBackend.detect_available = staticmethod(lambda: ())"


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_cli_exits_1_without_traceback(case, tmp_path, realdata):
    path = _make_bad(case, tmp_path, realdata)
    proc = run_info(str(path), pre=_NO_BACKEND if case == "laz_no_backend" else "")
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {path}: "), proc.stderr
    assert BAD[case][2] in lines[0]
    assert proc.stdout == ""


def test_cli_info_on_real_organized_file(realdata):
    path = realdata / "pcl_table_scene_mug_stereo_textured.pcd"
    proc = run_info(str(path))
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    for fragment in ["pcd (binary_compressed)", "209,280", "480 x 640", "97,920 dropped", "metres",
                     "colour:     yes", "intensity:  no", "bounds min: (-456.430, -510.740, 690.010) mm"]:  # fmt: skip
        assert fragment in out, out
    proc = run_info(str(path), "--json", "--units", "mm")
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert report["points"] == 209_280 and report["nonfinite_dropped"] == 97_920
    assert report["organized"] == [480, 640] and report["units_reason"] == "given: mm"
    np.testing.assert_allclose(report["bounds_max_mm"], [0.71518, 0.17923, 2.5927], atol=1e-5)


def test_io_imports_neither_open3d_nor_laspy():
    code = "import sys, cpd_viewer.io; sys.exit(sorted({'open3d', 'laspy', 'torch', 'viser'} & set(sys.modules)) or 0)"
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
