"""``load_scan`` over every real file in ../shared/realdata (metres): counts, NaN counts, bounds, and
Open3D as an independent reader; importing the package pulls in neither open3d nor laspy.

Expected values come from independent readers and are also pinned as literals, so a regression in
either shows.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from io_util import REPO, o3d_points_colors

from cpd_viewer import io as cio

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


def test_io_imports_neither_open3d_nor_laspy():
    code = "import sys, cpd_viewer.io; sys.exit(sorted({'open3d', 'laspy', 'torch', 'viser'} & set(sys.modules)) or 0)"
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr


def test_scan_suffixes_is_the_one_list():
    """``cpd_viewer.io.SCAN_SUFFIXES`` is the list of files a workspace import picks up: every suffix
    has a reader, and a file of any other suffix is refused in one line."""
    assert cio.SCAN_SUFFIXES == (".ply", ".pcd", ".xyz", ".txt", ".csv", ".npy", ".npz", ".las", ".laz")
    from cpd_viewer.io.load import _READERS

    assert tuple(_READERS) == cio.SCAN_SUFFIXES
