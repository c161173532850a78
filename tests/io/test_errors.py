"""Bad input: one line naming the file and the problem, no buffer from a lying header, and
``cpd-viewer info`` exits 1 without a traceback."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from io_util import REPO, npy_bytes, npz_bytes, pcd_bytes, ply_bytes

from cpd_viewer import io as cio
from cpd_viewer.cli import COMMANDS
from cpd_viewer.errors import ScanLoadError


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
    "ply_garbled_header": ("g.ply", ply_bytes(1, props="property floot x\n"), "garbled PLY header line 4"),
    "ply_no_end_header": ("e.ply", b"ply\nformat ascii 1.0\nelement vertex 1\n", "no 'end_header'"),
    "ply_no_xyz": ("n.ply", ply_bytes(1, b"\0" * 8, props="property float a\nproperty float b\n"), "no x/y/z"),
    "ply_truncated": ("t.ply", ply_bytes(10, xyz12[:30]), "truncated"),
    "ply_huge_count": ("h.ply", ply_bytes(10**12, xyz12), "truncated: the header promises 1,000,000,000,000 vertices"),
    "ply_ascii_text": (
        "a.ply",
        ply_bytes(3, b"1 2 3\n4 five 6\n7 8 9\n", fmt="ascii"),
        "line 9: 'five' is not a number",
    ),  # fmt: skip
    "ply_ascii_short": ("s.ply", ply_bytes(5, b"1 2 3\n", fmt="ascii"), "the file has only 1 data line"),
    "ply_empty": ("z.ply", ply_bytes(0), "no points (empty cloud)"),
    "pcd_no_data": ("d.pcd", b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\nPOINTS 1\n", "no DATA line"),
    "pcd_garbage": ("x.pcd", b"\x89PNG\r\n\x1a\n\0\0\0\rIHDR", "not a PCD header (line 1"),
    "pcd_no_xyz": ("f.pcd", b"FIELDS a b\nSIZE 4 4\nTYPE F F\nWIDTH 1\nPOINTS 1\nDATA ascii\n1 2\n", "no x/y/z fields"),
    "pcd_bad_dims": ("w.pcd", pcd_bytes(5, "ascii", b"", w=2, h=2), "WIDTH x HEIGHT = 2 x 2 but POINTS 5"),
    "pcd_truncated": ("t.pcd", pcd_bytes(4, "binary", xyz12[:20]), "truncated"),
    "pcd_huge_count": ("h.pcd", pcd_bytes(10**12, "binary", xyz12), "truncated: the header promises 1,000,000,000,000"),
    "pcd_huge_compressed": (
        "hc.pcd",
        pcd_bytes(10**8, "binary_compressed", np.array([4, 12 * 10**8], "<u4").tobytes() + b"\x02abc"),
        "100,000,000 points cannot come from 4 compressed bytes",
    ),  # fmt: skip
    "pcd_compressed_size_mismatch": (
        "cs.pcd",
        pcd_bytes(2, "binary_compressed", np.array([4, 12], "<u4").tobytes() + b"\x02abc"),
        "block decompresses to 12 bytes, the header needs 24",
    ),  # fmt: skip
    "pcd_truncated_compressed": (
        "tc.pcd",
        pcd_bytes(1, "binary_compressed", np.array([50, 12], "<u4").tobytes() + b"\0"),
        "truncated",
    ),  # fmt: skip
    "pcd_corrupt_compressed": ("c.pcd", _compressed_mug_corrupted, "corrupt compressed PCD data"),
    "pcd_ascii_text": ("a.pcd", pcd_bytes(2, "ascii", b"1 2 3\n4 5 x\n"), "line 11: 'x' is not a number"),
    "pcd_all_nan": ("nan.pcd", pcd_bytes(2, "ascii", b"nan nan nan\nnan 1 2\n"), "all 2 points are NaN/inf"),
    "pcd_empty": ("z.pcd", pcd_bytes(0, "binary", b""), "no points (empty cloud)"),
    "xyz_empty": ("e.xyz", b"# nothing here\n\n", "no points"),
    "csv_text_in_numbers": ("t.csv", b"x,y,z\n1,2,3\n4,5,6\n7,8,abc\n", "line 4: 'abc' is not a number"),
    "csv_ragged": ("r.csv", b"1,2,3\n4,5\n", "line 2: expected 3 values, found 2"),
    "csv_header_without_xyz": ("h.csv", b"a,b,c\n1,2,3\n", "no x/y/z columns"),
    "xyz_binary": ("b.xyz", b"\0\1\2\3" * 10, "binary data in a text point file"),
    "npy_garbage": ("g.npy", b"this is not numpy", "not a valid .npy array"),
    "npy_truncated": ("t.npy", lambda tp, rd: npy_bytes(np.zeros((100, 3)))[:-8], "truncated"),
    "npy_huge_shape": (
        "h.npy",
        lambda tp, rd: npy_bytes(np.zeros((1, 3))).replace(b"(1, 3)", b"(10000000000, 3)"),
        "truncated",
    ),  # fmt: skip
    "npy_wrong_shape": ("s.npy", lambda tp, rd: npy_bytes(np.zeros((10, 4))), "has shape (10, 4)"),
    "npy_object": ("o.npy", lambda tp, rd: npy_bytes(np.array([{}], dtype=object), pickle=True), "pickle"),
    "npy_all_nan": ("nan.npy", lambda tp, rd: npy_bytes(np.full((2, 2, 3), np.nan)), "all 4 points are NaN/inf"),
    "npz_not_zip": ("n.npz", b"PK garbage", "not a valid .npz"),
    "npz_no_points": ("p.npz", lambda tp, rd: npz_bytes(tp, labels=np.arange(5)), "no 'points' array"),
    "las_truncated": ("t.las", lambda tp, rd: (rd / "laspy_simple.las").read_bytes()[:20000], "truncated"),
    "las_garbage": ("g.las", b"LASF" + b"\0" * 50, "cannot read LAS/LAZ"),
    "laz_no_backend": ("x.laz", "LAZ_NO_BACKEND", "no LAZ backend"),
}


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
