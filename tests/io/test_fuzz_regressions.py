"""Regressions the loader fuzz test (``test_fuzz.py``) found: each bug's minimal file, and the one
line ``load_scan`` now gives for it.

Before the fixes these files raised a bare ``ValueError``/``AttributeError``/``TokenError``,
escaped every ``except Exception`` (a Rust panic in the LAZ backend), allocated gigabytes from a
lying header, looped over billions of records, or aborted the whole process (a failed Rust
allocation in the LAZ backend). The cases that could hang or abort run in a subprocess with a
timeout, so a regression fails the test instead of the test run.
"""

from __future__ import annotations

import io
import struct
import subprocess
import sys
import tracemalloc
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from io_util import REPO, npz_bytes, ply_bytes

from cpd_viewer import io as cio
from cpd_viewer.errors import ScanLoadError

_NPY_DICT = "{{'descr': '<f8', 'fortran_order': False, 'shape': {shape}, }}"


def _npy_with_header(header: str, body: bytes = b"", version: bytes = b"\x01\x00") -> bytes:
    text = header.encode("latin-1")
    pad = 64 - (10 + len(text) + 1) % 64
    text += b" " * pad + b"\n"
    return b"\x93NUMPY" + version + struct.pack("<H", len(text)) + text + body


def _lying_npz(tmp: Path, rd: Path) -> bytes:
    """A stored ``points.npy`` whose array header says (50e6, 3) float64 (1.2 GB) and whose ZIP
    directory agrees (4 GB), over 240 bytes of data."""
    member = _npy_with_header(_NPY_DICT.format(shape="(50000000, 3)"), b"\0" * 240)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr(zipfile.ZipInfo("points.npy", date_time=(2020, 1, 1, 0, 0, 0)), member)
    b = bytearray(buf.getvalue())
    for sig, at in ((b"PK\x01\x02", 20), (b"PK\x03\x04", 18)):
        i = b.index(sig)
        struct.pack_into("<II", b, i + at, 0xFFFFFFF0, 0xFFFFFFF0)
    return bytes(b)


def _npz_bad_member_magic(tmp: Path, rd: Path) -> bytes:
    b = bytearray(npz_bytes(tmp, points=np.zeros((4, 3))))
    b[b.index(b"PK\x03\x04") + 2] ^= 0xFF  # the member's local header no longer starts with PK\3\4
    return bytes(b)


def _las(tmp: Path, rd: Path, *, laz: bool = False, v14: bool = False) -> bytearray:
    laspy = pytest.importorskip("laspy")
    las = laspy.read(rd / "laspy_simple.las")
    if v14:
        from laspy.vlrs.vlrlist import VLRList

        las = laspy.convert(las, point_format_id=7, file_version="1.4")
        las.evlrs = VLRList([laspy.VLR("cpd_viewer", 1, "test", b"x" * 100)])
    path = tmp / ("src.laz" if laz else "src.las")
    las.write(path)
    return bytearray(path.read_bytes())


def _patched(laz: bool = False, v14: bool = False, **where: tuple[str, int]) -> Callable[[Path, Path], bytes]:
    """A builder: the real LAS/LAZ file with struct fields overwritten (``name=(format, value)``;
    name picks the offset, see ``_offset``)."""

    def build(tmp: Path, rd: Path) -> bytes:
        b = _las(tmp, rd, laz=laz, v14=v14)
        for name, (fmt, value) in where.items():
            struct.pack_into(fmt, b, _offset(bytes(b), name), value)
        return bytes(b)

    return build


def _offset(b: bytes, name: str) -> int:
    laszip = b.find(b"laszip encoded") - 2 + 54  # the LASzip VLR's data
    data_offset = struct.unpack_from("<I", b, 96)[0]
    table = struct.unpack_from("<q", b, data_offset)[0] if name.startswith("chunk") else 0
    evlr = struct.unpack_from("<Q", b, 235)[0] if name.startswith("evlr") else 0
    return {"point_offset": 96, "n_vlrs": 100, "n_evlrs": 243, "evlr_length": evlr + 20,
            "chunk_size": laszip + 12, "n_items": laszip + 32, "item0_size": laszip + 36,
            "chunk_count": table + 4}[name]  # fmt: skip


# case: (file name, content builder or bytes, message fragment, run in a subprocess)
CASES: dict[str, tuple[str, object, str, bool]] = {
    "pcd_count_too_large": ("c.pcd", b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1000000000000000000000000000000"
                            b"\nWIDTH 1\nPOINTS 1\nDATA binary\n" + b"\0" * 12,
                            "garbled PCD header: COUNT 1,000,000,000,000,000,000,000,000,000,000", False),
    "npy_negative_dimension": ("n.npy", _npy_with_header(_NPY_DICT.format(shape="(-1, 3)")),
                               "shape (-1, 3) has a negative dimension", False),
    "npy_version_3": ("v.npy", _npy_with_header(_NPY_DICT.format(shape="(1, 3)"),
                                                b"\0" * 24, version=b"\x03\x00"),
                      "unsupported .npy format version 3.0", False),
    "npy_unclosed_header": ("u.npy", _npy_with_header("{'descr': '<f8', 'fortran_order': False, 'shape': (2, 3"),
                            "not a valid .npy array", False),
    "npz_bad_member_magic": ("m.npz", _npz_bad_member_magic, "corrupt .npz archive: Bad magic number", False),
    "npz_lying_sizes": ("l.npz", _lying_npz, "corrupt .npz archive: a member's data ends before its recorded size",
                        False),
    "npz_text_colours": ("t.npz", lambda tp, rd: npz_bytes(tp, points=np.zeros((2, 3)), colors=np.full((2, 3), "a")),
                         "array 'colors' has dtype <U1, expected numbers", False),
    "metres_overflow": ("o.ply", ply_bytes(2, np.full(6, 1e306).tobytes(),
                                           "property double x\nproperty double y\nproperty double z\n"),
                        "coordinates too large for millimetres (m x 1000 overflows float64)", False),
    "las_point_offset_past_end": ("p.las", _patched(point_offset=("<I", 0xFFFFFFFF)),
                                  "the header puts the points at byte 4,294,967,295", True),
    "las_too_many_vlrs": ("v.las", _patched(n_vlrs=("<I", 2_781_739_640)), "2,781,739,640 VLRs cannot fit", True),
    "las14_too_many_evlrs": ("e.las", _patched(v14=True, n_evlrs=("<I", 4_000_000_000)),
                             "4,000,000,000 EVLRs cannot start", True),
    "las14_evlr_past_end": ("l.las", _patched(v14=True, evlr_length=("<Q", 1 << 62)), "ends past the end of the file",
                            True),
    "laz_chunk_count": ("c.laz", _patched(laz=True, chunk_count=("<I", 3_449_339_198)),
                        "the chunk table lists 3,449,339,198 chunks for 1,065 points", True),
    "laz_chunk_size": ("s.laz", _patched(laz=True, chunk_size=("<I", 2)),
                       "1,065 points in chunks of 2 make 533 chunks, but the chunk table lists 1", True),
    "laz_no_items": ("i.laz", _patched(laz=True, n_items=("<H", 0)), "the LASzip VLR lists 0 items", True),
    "laz_item_size": ("z.laz", _patched(laz=True, item0_size=("<H", 50000)),
                      "the LASzip items describe 50,014-byte points but the header's point records have 34 bytes",
                      True),
}  # fmt: skip


def _make(case: str, tmp_path: Path, realdata: Path) -> Path:
    name, content, _, _ = CASES[case]
    path = tmp_path / name
    path.write_bytes(content(tmp_path, realdata) if callable(content) else content)  # type: ignore[arg-type]
    return path


_LOAD = "import sys\nfrom cpd_viewer.io import load_scan\ntry:\n    load_scan(sys.argv[1])\nexcept Exception as e:\n" \
        "    print(type(e).__name__, e)\nelse:\n    print('loaded')"  # fmt: skip


@pytest.mark.parametrize("case", sorted(CASES))
def test_fuzz_regression_one_line_error(case, tmp_path, realdata):
    path = _make(case, tmp_path, realdata)
    fragment, isolate = CASES[case][2], CASES[case][3]
    if isolate:  # a regression could hang, abort or panic: keep it out of this process
        proc = subprocess.run([sys.executable, "-c", _LOAD, str(path)], cwd=REPO, capture_output=True, text=True,
                              timeout=120)  # fmt: skip
        assert proc.returncode == 0 and proc.stderr == "", proc.stderr[-2000:]
        msg = proc.stdout.strip()
        assert msg.startswith("ScanLoadError "), msg
        msg = msg.removeprefix("ScanLoadError ")
    else:
        with pytest.raises(ScanLoadError) as info:
            cio.load_scan(path)
        msg = str(info.value)
        assert info.value.__cause__ is None  # a reader's own check, not load_scan's catch-all
    assert "\n" not in msg and msg.startswith(f"{path}: ")
    assert fragment in msg, msg


def test_lying_npz_allocates_little(tmp_path, realdata):
    path = _make("npz_lying_sizes", tmp_path, realdata)
    tracemalloc.start()
    try:
        with pytest.raises(ScanLoadError):
            cio.load_scan(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 8 << 20, f"{peak:,} bytes allocated"  # was 1.2 GB: one read of the claimed size


def test_repeated_ply_property_names_read_the_first(tmp_path):
    """A PLY header may repeat a name (and use the '#' this reader once appended to make keys unique)."""
    props = "".join(f"property float {p}\n" for p in ("x", "y", "z", "x", "x#1", "intensity", "intensity"))
    rec = np.array([[1, 2, 3, 7, 8, 0.5, 9], [4, 5, 6, 7, 8, 0.25, 9]], "<f4")
    for fmt, body in (("binary_little_endian", rec.tobytes()), ("ascii", b"".join(
            b" ".join(b"%g" % v for v in row) + b"\n" for row in rec))):  # fmt: skip
        (tmp_path / "d.ply").write_bytes(ply_bytes(2, body, props, fmt=fmt))
        s = cio.load_scan(tmp_path / "d.ply", units="mm")
        np.testing.assert_array_equal(s.points, [[1, 2, 3], [4, 5, 6]])
        np.testing.assert_array_equal(s.intensity, np.float32([0.5, 0.25]))


def test_many_pcd_padding_fields(tmp_path):
    """PCL pads records with repeated '_' fields; thousands of them read in one pass (unique keys by a set)."""
    n_pad = 3000
    head = (f"FIELDS x y z {' '.join(['_'] * n_pad)}\nSIZE {' '.join(['4'] * (3 + n_pad))}\n"
            f"TYPE {' '.join(['F'] * (3 + n_pad))}\nWIDTH 2\nPOINTS 2\nDATA binary\n")  # fmt: skip
    rec = np.zeros((2, 3 + n_pad), "<f4")
    rec[:, :3] = [[1, 2, 3], [4, 5, 6]]
    (tmp_path / "p.pcd").write_bytes(head.encode() + rec.tobytes())
    np.testing.assert_array_equal(cio.load_scan(tmp_path / "p.pcd", units="mm").points, [[1, 2, 3], [4, 5, 6]])
