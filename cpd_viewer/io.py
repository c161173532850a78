"""Scan files in and out: the only module that parses point-cloud files.

Readers (``load_scan``) return a :class:`~cpd_viewer.scan.Scan` in millimetres with the NaN/inf
points dropped and counted; writers (``write_ply``, ``write_pcd``, ``write_npy``, ``write_npz``,
``save_scan``) are atomic: they write a temporary file in the target directory and
``os.replace`` it, so a reader never sees a half-written file.

Formats: PLY (ascii, binary little/big endian), PCD (ascii, binary, binary_compressed; organized
clouds), XYZ/TXT/CSV, NPY, NPZ, LAS/LAZ (laspy). Plain numpy; laspy is imported only for LAS/LAZ.
"""

from __future__ import annotations

import math
import os
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import numpy.typing as npt

from cpd_viewer.atomic import atomic_write
from cpd_viewer.errors import ScanLoadError
from cpd_viewer.scan import Scan

__all__ = [
    "AUTO_METRES_BELOW",
    "SCAN_SUFFIXES",
    "UNITS",
    "load_scan",
    "lzf_decompress",
    "save_scan",
    "write_npy",
    "write_npz",
    "write_pcd",
    "write_ply",
]

# ----------------------------------------------------------------------------------------------
# writers
# ----------------------------------------------------------------------------------------------


_atomic_write = atomic_write  # binary; the package's one atomic writer


def _as_xyz(points: npt.ArrayLike, name: str = "points") -> np.ndarray:
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"{name} must be numeric, got dtype {arr.dtype}")
    return arr


def _as_colors(colors: npt.ArrayLike | None, n: int) -> np.ndarray | None:
    """(N, 3) uint8 from uint8 or float in [0, 1] colours (``None`` passes through)."""
    if colors is None:
        return None
    c = np.asarray(colors)
    if c.ndim != 2 or c.shape[1] not in (3, 4) or len(c) != n:
        raise ValueError(f"colors must have shape ({n}, 3), got {c.shape}")
    c = c[:, :3]
    if np.issubdtype(c.dtype, np.floating):
        c = np.clip(np.nan_to_num(c) * 255.0 + 0.5, 0, 255)
    return c.astype(np.uint8)


def _as_intensity(intensity: npt.ArrayLike | None, n: int) -> np.ndarray | None:
    if intensity is None:
        return None
    i = np.asarray(intensity, dtype=np.float32).reshape(-1)
    if len(i) != n:
        raise ValueError(f"intensity must have {n} entries, got {len(i)}")
    return i


def write_ply(
    path: str | os.PathLike,
    points: npt.ArrayLike,
    colors: npt.ArrayLike | None = None,
    intensity: npt.ArrayLike | None = None,
    *,
    binary: bool = True,
    dtype: npt.DTypeLike = np.float32,
) -> Path:
    """Write a PLY point cloud (vertices only), atomically.

    Args:
        path: Output file (``.ply``); its directory must exist.
        points: (N, 3) coordinates, written as given (callers keep millimetres).
        colors: Optional (N, 3) uint8 RGB (or float in [0, 1]) -> ``red green blue`` uchar.
        intensity: Optional (N,) values -> ``intensity`` float.
        binary: ``binary_little_endian`` (default) or ``ascii``.
        dtype: ``np.float32`` (default) or ``np.float64`` for x, y, z.

    Returns:
        The path written.

    Raises:
        ValueError: On a bad shape or dtype.
    """
    pts = _as_xyz(points)
    n = len(pts)
    cols = _as_colors(colors, n)
    inten = _as_intensity(intensity, n)
    dt = np.dtype(dtype)
    if dt not in (np.dtype(np.float32), np.dtype(np.float64)):
        raise ValueError(f"dtype must be float32 or float64, got {dt}")
    ply_t = "float" if dt == np.float32 else "double"

    fields: list[tuple[str, str]] = [("x", "<" + dt.str[1:]), ("y", "<" + dt.str[1:]), ("z", "<" + dt.str[1:])]
    props = [f"property {ply_t} x", f"property {ply_t} y", f"property {ply_t} z"]
    if cols is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        props += ["property uchar red", "property uchar green", "property uchar blue"]
    if inten is not None:
        fields += [("intensity", "<f4")]
        props += ["property float intensity"]
    fmt = "binary_little_endian" if binary else "ascii"
    header = "\n".join(
        ["ply", f"format {fmt} 1.0", "comment written by cpd_viewer", f"element vertex {n}", *props, "end_header"]
    )
    with _atomic_write(path) as f:
        f.write(header.encode("ascii") + b"\n")
        if binary:
            rec = np.empty(n, dtype=np.dtype(fields))
            rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
            if cols is not None:
                rec["red"], rec["green"], rec["blue"] = cols[:, 0], cols[:, 1], cols[:, 2]
            if inten is not None:
                rec["intensity"] = inten
            f.write(rec.tobytes())
        else:
            _write_text_columns(f, pts.astype(dt), cols, inten, float_fmt="%.9g" if dt == np.float32 else "%.17g")
    return Path(path)


def _write_text_columns(
    f: IO[bytes],
    pts: np.ndarray,
    cols: np.ndarray | None,
    inten: np.ndarray | None,
    *,
    float_fmt: str,
    sep: str = " ",
) -> None:
    """Rows of ``x y z [r g b] [intensity]`` text (NaN written as ``nan``)."""
    n = len(pts)
    if n == 0:
        return
    fmts = [float_fmt] * 3
    blocks = [pts.astype(np.float64)]
    if cols is not None:
        fmts += ["%d"] * 3
        blocks.append(cols.astype(np.float64))
    if inten is not None:
        fmts += ["%.9g"]
        blocks.append(inten.astype(np.float64).reshape(-1, 1))
    table = np.hstack(blocks)
    np.savetxt(f, table, fmt=fmts, delimiter=sep)


def _pack_rgb(cols: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 -> (N,) uint32 ``0x00RRGGBB`` (PCL's packed ``rgb``)."""
    c = cols.astype(np.uint32)
    return (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]


def write_pcd(
    path: str | os.PathLike,
    points_or_grid: npt.ArrayLike,
    colors: npt.ArrayLike | None = None,
    intensity: npt.ArrayLike | None = None,
    *,
    binary: bool = True,
    dtype: npt.DTypeLike = np.float32,
) -> Path:
    """Write a PCD v0.7 file (``DATA binary`` or ``ascii``), atomically.

    Args:
        path: Output file (``.pcd``).
        points_or_grid: (N, 3) points (``HEIGHT 1``) or an organized (H, W, 3) grid with NaN
            for invalid pixels (``WIDTH W``, ``HEIGHT H``; NaN pixels are kept, as PCL does).
        colors: Optional (N, 3) or (H, W, 3) uint8 RGB -> packed ``rgb`` field (``U 4``).
        intensity: Optional (N,) or (H, W) -> ``intensity`` field (``F 4``).
        binary: ``DATA binary`` (default, little endian) or ``DATA ascii``.
        dtype: ``np.float32`` (default) or ``np.float64`` for x, y, z.

    Returns:
        The path written.

    Raises:
        ValueError: On a bad shape or dtype.
    """
    arr = np.asarray(points_or_grid)
    if arr.ndim == 3 and arr.shape[2] == 3:
        h, w = arr.shape[0], arr.shape[1]
        pts = arr.reshape(-1, 3)
    elif arr.ndim == 2 and arr.shape[1] == 3:
        h, w = 1, arr.shape[0]
        pts = arr
    else:
        raise ValueError(f"points_or_grid must have shape (N, 3) or (H, W, 3), got {arr.shape}")
    pts = _as_xyz(pts)
    n = len(pts)
    cols = None if colors is None else _as_colors(np.asarray(colors).reshape(n, -1), n)
    inten = None if intensity is None else _as_intensity(np.asarray(intensity).reshape(-1), n)
    dt = np.dtype(dtype)
    if dt not in (np.dtype(np.float32), np.dtype(np.float64)):
        raise ValueError(f"dtype must be float32 or float64, got {dt}")

    names, sizes, types = ["x", "y", "z"], [dt.itemsize] * 3, ["F"] * 3
    fields: list[tuple[str, str]] = [(c, "<" + dt.str[1:]) for c in "xyz"]
    if cols is not None:
        names.append("rgb"), sizes.append(4), types.append("U")
        fields.append(("rgb", "<u4"))
    if inten is not None:
        names.append("intensity"), sizes.append(4), types.append("F")
        fields.append(("intensity", "<f4"))
    header = "\n".join(
        [
            "# .PCD v0.7 - Point Cloud Data file format (written by cpd_viewer)",
            "VERSION 0.7",
            "FIELDS " + " ".join(names),
            "SIZE " + " ".join(map(str, sizes)),
            "TYPE " + " ".join(types),
            "COUNT " + " ".join("1" for _ in names),
            f"WIDTH {w}",
            f"HEIGHT {h}",
            "VIEWPOINT 0 0 0 1 0 0 0",
            f"POINTS {n}",
            "DATA " + ("binary" if binary else "ascii"),
        ]
    )
    with _atomic_write(path) as f:
        f.write(header.encode("ascii") + b"\n")
        if binary:
            rec = np.empty(n, dtype=np.dtype(fields))
            rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
            if cols is not None:
                rec["rgb"] = _pack_rgb(cols)
            if inten is not None:
                rec["intensity"] = inten
            f.write(rec.tobytes())
        elif n:
            fmts = ["%.9g" if dt == np.float32 else "%.17g"] * 3
            blocks = [pts.astype(dt).astype(np.float64)]
            if cols is not None:
                fmts.append("%d")
                blocks.append(_pack_rgb(cols).astype(np.float64).reshape(-1, 1))
            if inten is not None:
                fmts.append("%.9g")
                blocks.append(inten.astype(np.float64).reshape(-1, 1))
            np.savetxt(f, np.hstack(blocks), fmt=fmts, delimiter=" ")
    return Path(path)


def write_npy(path: str | os.PathLike, array: npt.ArrayLike) -> Path:
    """Write one array as ``.npy``, atomically (e.g. an (H, W, 3) mm grid with NaN holes).

    Args:
        path: Output file; numpy's format is written whatever the suffix.
        array: Any numeric array; object arrays are refused.

    Returns:
        The path written.
    """
    arr = np.asarray(array)
    if arr.dtype.hasobject:
        raise ValueError("write_npy: object arrays cannot be written without pickle")
    with _atomic_write(path) as f:
        np.save(f, arr, allow_pickle=False)
    return Path(path)


def write_npz(path: str | os.PathLike, **arrays: npt.ArrayLike) -> Path:
    """Write named arrays as an uncompressed ``.npz``, atomically.

    ``load_scan`` reads ``points`` ((N, 3) or (H, W, 3)), ``colors`` and ``intensity`` from it.

    Returns:
        The path written.
    """
    with _atomic_write(path) as f:
        np.savez(f, **{k: np.asarray(v) for k, v in arrays.items()})
    return Path(path)


def save_scan(path: str | os.PathLike, scan: Scan, *, binary: bool = True) -> Path:
    """Write a :class:`Scan` (mm) in the format its suffix names.

    ``.ply``: the points (plus colours/intensity) as binary PLY. ``.pcd``: the organized grid
    (NaN holes) when the scan is organized, else the points. ``.npy``: the (H, W, 3) grid when
    organized, else (N, 3) points (no colours). ``.npz``: ``points`` (grid when organized) plus
    ``colors``/``intensity`` when present.

    Args:
        path: Output file; the suffix picks the format.
        scan: The scan to write (coordinates stay millimetres).
        binary: Binary PLY/PCD (default) or ASCII.

    Returns:
        The path written.

    Raises:
        ValueError: On an unsupported suffix.
    """
    p = Path(path)
    ext = p.suffix.lower()
    if ext == ".ply":
        return write_ply(p, scan.points, scan.colors, scan.intensity, binary=binary)
    if ext not in (".pcd", ".npy", ".npz"):
        raise ValueError(f"{p}: cannot write {ext or 'files without a suffix'} (use .ply, .pcd, .npy or .npz)")
    if scan.is_organized:
        h, w = scan.organized_shape  # type: ignore[misc]
        data: np.ndarray = scan.to_organized()
        colors = intensity = None
        if scan.colors is not None:
            colors = np.zeros((h * w, 3), np.uint8)
            colors[scan.pixel_index] = scan.colors
            colors = colors.reshape(h, w, 3)
        if scan.intensity is not None:
            intensity = np.full(h * w, np.nan, np.float32)
            intensity[scan.pixel_index] = scan.intensity
            intensity = intensity.reshape(h, w)
    else:
        data, colors, intensity = scan.points, scan.colors, scan.intensity
    if ext == ".pcd":
        return write_pcd(p, data, colors, intensity, binary=binary)
    if ext == ".npy":
        return write_npy(p, data)
    extra = {k: v for k, v in (("colors", colors), ("intensity", intensity)) if v is not None}
    return write_npz(p, points=data, **extra)


# ----------------------------------------------------------------------------------------------
# units
# ----------------------------------------------------------------------------------------------

UNITS: dict[str, float] = {
    "mm": 1.0,
    "m": 1000.0,
    "cm": 10.0,
    "dm": 100.0,
    "um": 1e-3,
    "µm": 1e-3,
    "micron": 1e-3,
    "in": 25.4,
}
"""Length unit name -> millimetres per unit (what ``load_scan(units=...)`` accepts besides 'auto')."""

AUTO_METRES_BELOW = 10.0
"""``units='auto'``: a file whose largest bounding-box side is below this is read as metres."""


def _decide_units(points: np.ndarray, units: str) -> tuple[str, float, str]:
    """(units_in_file, scale_to_mm, reason) for finite (N, 3) file coordinates."""
    if units != "auto":
        return units, UNITS[units], f"given: {units}"
    extent = _extent(points)
    if extent < AUTO_METRES_BELOW:
        return "m", UNITS["m"], f"auto: largest extent {extent:.4g} (< {AUTO_METRES_BELOW:g}) -> metres"
    return "mm", 1.0, f"auto: largest extent {extent:.4g} (>= {AUTO_METRES_BELOW:g}) -> millimetres"


# ----------------------------------------------------------------------------------------------
# reading: shared pieces
# ----------------------------------------------------------------------------------------------


@dataclass
class _Raw:
    """What a format reader returns: coordinates in file units, NaN/inf still present."""

    points: np.ndarray  # (N, 3) float64, or float32 (converted later)
    format: str
    colors: np.ndarray | None = None  # (N, 3) uint8
    intensity: np.ndarray | None = None  # (N,) float32
    organized_shape: tuple[int, int] | None = None
    meta: dict[str, Any] = field(default_factory=dict)


class _Bad(Exception):
    """A reader's complaint about the file; ``load_scan`` prefixes the path."""


_INTENSITY_NAMES = ("intensity", "scalar_intensity", "intensities", "i")
_RED, _GREEN, _BLUE = ("red", "r", "diffuse_red"), ("green", "g", "diffuse_green"), ("blue", "b", "diffuse_blue")
_MAX_HEADER_BYTES = 1 << 20
_MAX_HEADER_LINE = 1 << 16


def _snippet(s: str | bytes, n: int = 40) -> str:
    if isinstance(s, bytes):
        s = s.decode("latin-1")
    s = s.strip()
    return repr(s if len(s) <= n else s[:n] + "...")


def _find(names: list[str], wanted: tuple[str, ...]) -> str | None:
    lower = {n.lower(): n for n in names}
    for w in wanted:
        if w in lower:
            return lower[w]
    return None


def _channels_to_uint8(chans: list[np.ndarray]) -> np.ndarray:
    """Three (N,) colour channels of any numeric type -> (N, 3) uint8.

    Floats in [0, 1] are scaled by 255; integers above 255 (16-bit colour) are shifted down 8 bits.
    """
    c = np.stack([np.asarray(ch) for ch in chans], axis=1)
    if c.dtype == np.uint8:
        return c
    if np.issubdtype(c.dtype, np.floating):
        c = np.nan_to_num(c.astype(np.float64))
        hi = float(c.max()) if c.size else 0.0
        if hi <= 1.0:
            c = c * 255.0 + 0.5
        return np.clip(c, 0, 255).astype(np.uint8)
    hi = int(c.max()) if c.size else 0
    if hi > 255:
        c = c.astype(np.int64) >> 8
    return np.clip(c, 0, 255).astype(np.uint8)


def _unpack_rgb(packed: np.ndarray) -> np.ndarray:
    """PCL packed ``rgb``/``rgba`` (float32 or uint32 bits, ``0xAARRGGBB``) -> (N, 3) uint8."""
    p = np.ascontiguousarray(packed).reshape(-1)
    if p.dtype.itemsize != 4:
        p = p.astype(np.uint32)
    u = p.view(np.uint32)
    return np.stack([(u >> 16) & 0xFF, (u >> 8) & 0xFF, u & 0xFF], axis=1).astype(np.uint8)


def _xyz_from_fields(get: Callable[[str], np.ndarray], names: tuple[str, str, str], n: int) -> np.ndarray:
    """Stack three (N,) fields into a C-contiguous (N, 3) float64 array.

    When the three are adjacent fields of one record array with the same dtype (the usual
    ``x y z`` at the start of a PLY/PCD record), one strided view is cast in a single pass.
    """
    cols = [get(name) for name in names]
    a = cols[0]
    base = a.base if a.base is not None else None
    if (
        base is not None
        and all(c.base is base and c.dtype == a.dtype and c.strides == a.strides for c in cols)
        and a.ndim == 1
        and cols[1].__array_interface__["data"][0] - a.__array_interface__["data"][0] == a.itemsize
        and cols[2].__array_interface__["data"][0] - a.__array_interface__["data"][0] == 2 * a.itemsize
    ):
        view = np.lib.stride_tricks.as_strided(a, shape=(n, 3), strides=(a.strides[0], a.itemsize), writeable=False)
        return view.astype(np.float64)
    out = np.empty((n, 3), dtype=np.float64)
    for k, c in enumerate(cols):
        out[:, k] = c
    return out


def _extent(points: np.ndarray) -> float:
    """Largest bounding-box side of finite (N, 3) points (per-column reductions: fast on (N, 3))."""
    return max(float(points[:, k].max() - points[:, k].min()) for k in range(3))


def _parse_table(
    rows: list[str],
    linenos: list[int],
    ncols: int,
    *,
    what: str = "line",
) -> np.ndarray:
    """Whitespace-separated numeric rows -> (len(rows), ncols) float64.

    Args:
        rows: The data lines (comments and blank lines removed; commas already turned to spaces).
        linenos: 1-based file line number of each row (for the error message).
        ncols: Values each row must have.
        what: Word used in messages.

    Raises:
        _Bad: Naming the first line with a wrong value count or a token that is not a number.
    """
    tokens = " ".join(rows).split()
    if len(tokens) == len(rows) * ncols:
        try:
            return np.array(tokens, dtype=np.float64).reshape(len(rows), ncols)
        except ValueError:
            pass
    # slow path: find the culprit
    for row, ln in zip(rows, linenos):
        toks = row.split()
        if len(toks) != ncols:
            raise _Bad(f"{what} {ln}: expected {ncols} values, found {len(toks)} ({_snippet(row)})")
        for t in toks:
            try:
                float(t)
            except ValueError:
                raise _Bad(f"{what} {ln}: {_snippet(t)} is not a number") from None
    raise _Bad("cannot parse the numeric data")  # pragma: no cover - the loop above finds it


def _data_lines(text: str, first_lineno: int, *, comments: bool) -> tuple[list[str], list[int]]:
    """Non-blank lines of ``text`` (with ``#`` comments stripped when ``comments``) and their line numbers."""
    lines = text.splitlines()
    rows: list[str] = []
    nos: list[int] = []
    strip_comments = comments and "#" in text
    for i, line in enumerate(lines):
        if strip_comments:
            line = line.split("#", 1)[0]
        if line.strip():
            rows.append(line)
            nos.append(first_lineno + i)
    return rows, nos


def _lines(k: int) -> str:
    k = max(k, 0)
    return f"{k:,} data line{'' if k == 1 else 's'}"


def _check_bytes(have: int, need: int, what: str) -> None:
    if have < need:
        raise _Bad(f"truncated: the header promises {what} ({need:,} bytes) but only {have:,} bytes follow")


# ----------------------------------------------------------------------------------------------
# PLY
# ----------------------------------------------------------------------------------------------

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


def _read_header_lines(f: IO[bytes], stop: Callable[[str], bool]) -> list[str]:
    """Header lines up to and including the one ``stop`` accepts; the file is left just after it."""
    lines: list[str] = []
    total = 0
    while True:
        raw = f.readline(_MAX_HEADER_LINE)
        if not raw:
            return lines  # EOF: caller reports the missing terminator
        total += len(raw)
        line = raw.decode("latin-1").rstrip("\r\n")
        lines.append(line)
        if stop(line) or total > _MAX_HEADER_BYTES:
            return lines


@dataclass
class _PlyElement:
    name: str
    count: int
    props: list[tuple[str, str]] = field(default_factory=list)  # (name, numpy type code)
    lists: list[str] = field(default_factory=list)  # names of list properties


def _read_ply(path: Path) -> _Raw:
    size = path.stat().st_size
    with open(path, "rb") as f:
        first = f.readline(16).rstrip(b"\r\n")
        if first != b"ply":
            raise _Bad(f"not a PLY file (first line is {_snippet(first)}, expected 'ply')")
        lines = _read_header_lines(f, lambda s: s.strip() == "end_header")
        if not lines or lines[-1].strip() != "end_header":
            raise _Bad("garbled PLY header: no 'end_header' line")
        data_offset = f.tell()
        fmt = None
        elements: list[_PlyElement] = []
        for no, line in enumerate(lines[:-1], start=2):
            parts = line.split()
            if not parts or parts[0] in ("comment", "obj_info"):
                continue
            key = parts[0]
            try:
                if key == "format":
                    fmt = parts[1]
                    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
                        raise _Bad(f"unknown PLY format {fmt!r} (header line {no})")
                elif key == "element":
                    count = int(parts[2])
                    if count < 0:
                        raise ValueError
                    elements.append(_PlyElement(parts[1], count))
                elif key == "property":
                    if not elements:
                        raise ValueError
                    if parts[1] == "list":
                        if parts[2] not in _PLY_TYPES or parts[3] not in _PLY_TYPES:
                            raise ValueError
                        elements[-1].lists.append(parts[4])
                    else:
                        elements[-1].props.append((parts[2], _PLY_TYPES[parts[1]]))
                else:
                    raise ValueError
            except (ValueError, IndexError, KeyError):
                raise _Bad(f"garbled PLY header line {no}: {_snippet(line)}") from None
        if fmt is None:
            raise _Bad("garbled PLY header: no 'format' line")
        vi = next((i for i, e in enumerate(elements) if e.name == "vertex"), None)
        if vi is None:
            raise _Bad("PLY header has no 'element vertex'")
        vert = elements[vi]
        names = [p[0] for p in vert.props]
        xyz = tuple(_find(names, (c,)) for c in "xyz")
        if None in xyz:
            raise _Bad("no x/y/z vertex properties in the PLY header")
        n = vert.count
        meta: dict[str, Any] = {"ply_format": fmt, "vertex_properties": names + vert.lists,
                                "elements": {e.name: e.count for e in elements}}

        if fmt == "ascii":
            return _read_ply_ascii(f, path, lines, elements, vi, xyz, meta)  # type: ignore[arg-type]

        # binary: skip the fixed-size elements before the vertices, then one structured read
        endian = "<" if fmt == "binary_little_endian" else ">"
        offset = data_offset
        for e in elements[:vi]:
            if e.lists:
                raise _Bad(f"cannot skip element {e.name!r} with list properties before the vertices")
            offset += e.count * np.dtype([(f"p{k}", endian + t) for k, (_, t) in enumerate(e.props)]).itemsize
        if vert.lists:
            raise _Bad(f"vertex list properties ({', '.join(vert.lists)}) are not supported")
        seen: dict[str, int] = {}
        fields = []
        for pname, t in vert.props:
            key = pname if pname not in seen else f"{pname}#{seen[pname]}"
            seen[pname] = seen.get(pname, 0) + 1
            fields.append((key, endian + t))
        dt = np.dtype(fields)
        _check_bytes(size - offset, n * dt.itemsize, f"{n:,} vertices")
        rec = np.fromfile(path, dtype=dt, count=n, offset=offset)
        if len(rec) != n:
            raise _Bad(f"truncated: read {len(rec):,} of {n:,} vertices")
    get = lambda name: rec[name]  # noqa: E731
    return _ply_fields_to_raw(get, names, xyz, n, f"ply ({fmt})", meta)  # type: ignore[arg-type]


def _ply_fields_to_raw(
    get: Callable[[str], np.ndarray],
    names: list[str],
    xyz: tuple[str, str, str],
    n: int,
    fmt: str,
    meta: dict[str, Any],
) -> _Raw:
    pts = _xyz_from_fields(get, xyz, n)
    rgb = [_find(names, c) for c in (_RED, _GREEN, _BLUE)]
    colors = _channels_to_uint8([get(c) for c in rgb]) if None not in rgb else None  # type: ignore[arg-type]
    iname = _find(names, _INTENSITY_NAMES)
    intensity = np.asarray(get(iname), dtype=np.float32) if iname else None
    return _Raw(pts, fmt, colors=colors, intensity=intensity, meta=meta)


def _read_ply_ascii(
    f: IO[bytes],
    path: Path,
    header: list[str],
    elements: list[_PlyElement],
    vi: int,
    xyz: tuple[str, str, str],
    meta: dict[str, Any],
) -> _Raw:
    vert = elements[vi]
    if vert.lists:
        raise _Bad(f"vertex list properties ({', '.join(vert.lists)}) are not supported")
    text = f.read().decode("latin-1")
    rows, nos = _data_lines(text, len(header) + 2, comments=False)
    skip = sum(e.count for e in elements[:vi])
    n = vert.count
    if len(rows) < skip + n:
        raise _Bad(f"truncated: the header promises {n:,} vertices but the file has only {_lines(len(rows) - skip)}")
    table = _parse_table(rows[skip : skip + n], nos[skip : skip + n], len(vert.props))
    names = [p[0] for p in vert.props]
    col = {name: k for k, name in reversed(list(enumerate(names)))}
    types = dict(vert.props)

    def get(name: str) -> np.ndarray:
        return table[:, col[name]].astype(types[name])  # the declared type, as a binary file holds it

    return _ply_fields_to_raw(get, names, xyz, n, "ply (ascii)", meta)


# ----------------------------------------------------------------------------------------------
# PCD
# ----------------------------------------------------------------------------------------------

_PCD_KEYS = ("VERSION", "FIELDS", "COLUMNS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")


def lzf_decompress(data: bytes, out_len: int) -> bytes:
    """Decompress an LZF block (liblzf format, as PCL's ``binary_compressed`` uses).

    Args:
        data: The compressed bytes.
        out_len: The exact decompressed size (PCL stores it before the data).

    Returns:
        ``out_len`` bytes.

    Raises:
        ValueError: If the data is corrupt (a back reference before the start, a literal run
            past the end of the input, or a decompressed size other than ``out_len``).
    """
    out = bytearray(out_len)
    mo = memoryview(out)  # a memoryview never resizes: a copy that overruns raises ValueError
    md = memoryview(data)
    ip = op = 0
    n_in = len(data)
    try:
        while ip < n_in:
            ctrl = data[ip]
            ip += 1
            if ctrl < 32:  # literal run of ctrl + 1 bytes
                ctrl += 1
                if ip + ctrl > n_in:
                    raise ValueError(f"literal run past the end of the input at byte {ip - 1}")
                mo[op : op + ctrl] = md[ip : ip + ctrl]
                op += ctrl
                ip += ctrl
            else:  # back reference: 3-bit length (+1 byte when 7), 13-bit distance
                ln = (ctrl >> 5) + 2
                if ln == 9:
                    ln += data[ip]
                    ip += 1
                ref = op - ((ctrl & 0x1F) << 8) - data[ip] - 1
                ip += 1
                if ref < 0:
                    raise ValueError(f"back reference before the start of the output (input byte {ip})")
                if ref + ln <= op:
                    mo[op : op + ln] = mo[ref : ref + ln]
                else:  # overlapping copy: a pattern of period op - ref, repeated
                    mo[op : op + ln] = (out[ref:op] * (ln // (op - ref) + 1))[:ln]
                op += ln
    except IndexError:
        raise ValueError("back reference past the end of the input") from None
    except ValueError as err:
        if "memoryview" in str(err) or "structure" in str(err):
            raise ValueError(f"decompresses to more than the expected {out_len:,} bytes") from None
        raise
    if op != out_len:
        raise ValueError(f"decompressed {op:,} bytes, expected {out_len:,}")
    return bytes(out)


def _pcd_dtype(t: str, size: int) -> np.dtype:
    code = {"F": "f", "I": "i", "U": "u"}.get(t.upper())
    if code is None or (code == "f" and size not in (2, 4, 8)) or (code != "f" and size not in (1, 2, 4, 8)):
        raise _Bad(f"unsupported PCD field type {t} of size {size}")
    return np.dtype(f"<{code}{size}")


def _read_pcd(path: Path) -> _Raw:
    size = path.stat().st_size
    with open(path, "rb") as f:
        lines = _read_header_lines(f, lambda s: s.strip().upper().startswith("DATA"))
        data_offset = f.tell()
        hdr: dict[str, list[str]] = {}
        for no, line in enumerate(lines, start=1):
            parts = line.split()
            if not parts or parts[0].startswith("#"):
                continue
            key = parts[0].upper()
            if key not in _PCD_KEYS:
                raise _Bad(f"not a PCD header (line {no}: {_snippet(line)})")
            hdr[key] = parts[1:]
        if "DATA" not in hdr:
            if "FIELDS" not in hdr and "COLUMNS" not in hdr:
                raise _Bad("not a PCD file (no FIELDS and no DATA line in the header)")
            raise _Bad("garbled PCD header: no DATA line")
        names = hdr.get("FIELDS") or hdr.get("COLUMNS")
        if not names:
            raise _Bad("garbled PCD header: no FIELDS line")
        data = (hdr["DATA"] or [""])[0].lower()
        if data not in ("ascii", "binary", "binary_compressed"):
            raise _Bad(f"unknown PCD DATA type {data!r} (expected ascii, binary or binary_compressed)")
        nf = len(names)
        try:
            sizes = [int(s) for s in hdr["SIZE"]] if "SIZE" in hdr else [4] * nf
            types = hdr.get("TYPE", ["F"] * nf)
            counts = [int(c) for c in hdr["COUNT"]] if "COUNT" in hdr else [1] * nf
            width = int(hdr["WIDTH"][0]) if "WIDTH" in hdr else None
            height = int(hdr["HEIGHT"][0]) if "HEIGHT" in hdr else 1
            npts = int(hdr["POINTS"][0]) if "POINTS" in hdr else None
        except (ValueError, IndexError):
            raise _Bad("garbled PCD header: SIZE/COUNT/WIDTH/HEIGHT/POINTS must be integers") from None
        if data != "ascii" and ("SIZE" not in hdr or "TYPE" not in hdr):
            raise _Bad("garbled PCD header: binary data needs SIZE and TYPE lines")
        if not (len(sizes) == len(types) == len(counts) == nf):
            raise _Bad(f"garbled PCD header: {nf} FIELDS but {len(sizes)} SIZE, {len(types)} TYPE, {len(counts)} COUNT")
        if width is None:
            if npts is None:
                raise _Bad("garbled PCD header: no WIDTH and no POINTS")
            width, height = npts, 1
        if npts is None:
            npts = width * height
        if min(width, height, npts) < 0 or min(counts) < 1:
            raise _Bad("garbled PCD header: negative WIDTH/HEIGHT/POINTS or COUNT < 1")
        if width * height != npts:
            raise _Bad(f"garbled PCD header: WIDTH x HEIGHT = {width} x {height} but POINTS {npts}")
        lower = [n.lower() for n in names]
        for c in "xyz":
            if c not in lower or counts[lower.index(c)] != 1:
                raise _Bad("no x/y/z fields in the PCD header")

        # unique structured-dtype keys (PCL pads with repeated '_' fields)
        keys: list[str] = []
        for i, nm in enumerate(lower):
            keys.append(nm if nm not in keys else f"{nm}#{i}")
        base = [_pcd_dtype(t, s) for t, s in zip(types, sizes)]
        fields = [(k, b) if c == 1 else (k, b, (c,)) for k, b, c in zip(keys, base, counts)]
        dt = np.dtype(fields)
        need = npts * dt.itemsize
        meta: dict[str, Any] = {"pcd_fields": names, "pcd_version": " ".join(hdr.get("VERSION", [])),
                                "viewpoint": " ".join(hdr.get("VIEWPOINT", []))}
        get: Callable[[str], np.ndarray]
        if data == "binary":
            _check_bytes(size - data_offset, need, f"{npts:,} points")
            rec = np.fromfile(path, dtype=dt, count=npts, offset=data_offset)
            if len(rec) != npts:
                raise _Bad(f"truncated: read {len(rec):,} of {npts:,} points")
            get = lambda k: rec[k]  # noqa: E731
        elif data == "binary_compressed":
            _check_bytes(size - data_offset, 8, "a compressed-block header")
            csize, usize = (int(v) for v in np.frombuffer(f.read(8), dtype="<u4"))
            _check_bytes(size - data_offset - 8, csize, "a compressed block")
            if usize != need:
                raise _Bad(f"corrupt compressed PCD: block decompresses to {usize:,} bytes, "
                           f"the header needs {need:,} for {npts:,} points")
            if need > 100 * csize + 1024:  # LZF expands at most ~88x: the header count is impossible
                raise _Bad(f"corrupt compressed PCD: {npts:,} points cannot come from {csize:,} compressed bytes")
            try:
                raw = lzf_decompress(f.read(csize), usize) if usize else b""
            except ValueError as err:
                raise _Bad(f"corrupt compressed PCD data: {err}") from None
            # binary_compressed stores each field for all points in turn (column-major)
            cols: dict[str, np.ndarray] = {}
            off = 0
            for (k, b, c) in zip(keys, base, counts):
                nbytes = npts * b.itemsize * c
                arr = np.frombuffer(raw, dtype=b, count=npts * c, offset=off)
                cols[k] = arr.reshape(npts, c) if c > 1 else arr
                off += nbytes
            get = cols.__getitem__
        else:
            text = f.read().decode("latin-1")
            rows, nos = _data_lines(text, len(lines) + 1, comments=False)
            if len(rows) < npts:
                raise _Bad(f"truncated: the header promises {npts:,} points but the file has only {_lines(len(rows))}")
            if len(rows) > npts:
                meta["ignored_trailing_lines"] = len(rows) - npts
            ncols = sum(counts)
            table = _parse_table(rows[:npts], nos[:npts], ncols)
            starts = np.cumsum([0] + counts)
            tcols: dict[str, np.ndarray] = {}
            for i, k in enumerate(keys):
                v = table[:, starts[i] : starts[i + 1]]
                v = v[:, 0] if counts[i] == 1 else v
                if k in ("rgb", "rgba") and counts[i] == 1 and base[i].itemsize == 4:
                    # ASCII packed colour: PCL writes the uint32 bits as an integer; else float bits
                    ok = np.isfinite(v)
                    if ok.all() and (v == np.floor(v)).all() and (v >= 0).all() and (v < 2**32).all():
                        v = v.astype(np.uint32)
                    else:
                        v = v.astype(np.float32)
                else:
                    v = v.astype(base[i])  # the declared type (F 4 -> float32), as binary data holds it
                tcols[k] = v
            get = tcols.__getitem__

    pts = _xyz_from_fields(get, ("x", "y", "z"), npts)
    colors = None
    packed = next((k for k in ("rgb", "rgba") if k in keys and counts[keys.index(k)] == 1), None)
    if packed is not None:
        colors = _unpack_rgb(get(packed))
    else:
        rgb = [_find(keys, c) for c in (_RED, _GREEN, _BLUE)]
        if None not in rgb:
            colors = _channels_to_uint8([get(c) for c in rgb])  # type: ignore[arg-type]
    iname = _find(keys, _INTENSITY_NAMES)
    intensity = None
    if iname is not None and counts[keys.index(iname)] == 1:
        intensity = np.asarray(get(iname), dtype=np.float32)
    organized = (height, width) if height > 1 else None
    return _Raw(pts, f"pcd ({data})", colors=colors, intensity=intensity, organized_shape=organized, meta=meta)


# ----------------------------------------------------------------------------------------------
# XYZ / TXT / CSV
# ----------------------------------------------------------------------------------------------


def _is_number(tok: str) -> bool:
    try:
        float(tok)
        return True
    except ValueError:
        return False


def _read_text(path: Path) -> _Raw:
    blob = path.read_bytes()
    if b"\x00" in blob[:4096]:
        raise _Bad("binary data in a text point file")
    text = blob.decode("utf-8", errors="replace")
    rows, nos = _data_lines(text, 1, comments=True)
    if not rows:
        raise _Bad("no points (the file has no data lines)")
    first = rows[0].strip()
    if first.startswith("//"):  # CloudCompare: //X,Y,Z,R,G,B
        first = first[2:]
    sep = "," if "," in first else (";" if ";" in first else None)

    def split(line: str) -> list[str]:
        return [t.strip() for t in line.split(sep)] if sep else line.split()

    toks = split(first)
    header: list[str] | None = None
    header_line = 0
    if not all(_is_number(t) for t in toks):
        header = [t.strip("\"'").lower() for t in toks]
        header_line = nos[0]
        rows, nos = rows[1:], nos[1:]
        if not rows:
            raise _Bad("no points (only a header line)")
    ncols = len(split(rows[0]))
    if header is not None and len(header) != ncols:
        raise _Bad(f"the header (line {header_line}) names {len(header)} columns but line {nos[0]} has {ncols} values")
    if ncols < 3:
        raise _Bad(f"line {nos[0]}: expected at least 3 values (x y z), found {ncols}")
    if sep is not None:
        rows = [r.replace(sep, " ") for r in rows]
    table = _parse_table(rows, nos, ncols)
    meta: dict[str, Any] = {"columns": header, "delimiter": sep or "whitespace"}
    fmt = {".csv": "csv", ".txt": "txt", ".xyz": "xyz"}.get(path.suffix.lower(), "text")
    if header is None:
        if ncols > 3:
            meta["ignored_columns"] = ncols - 3  # without a header the extra columns' meaning is unknown
        return _Raw(table[:, :3], fmt, meta=meta)
    idx = {name: k for k, name in reversed(list(enumerate(header)))}
    if not all(c in idx for c in "xyz"):
        raise _Bad(f"the header (line {header_line}) has no x/y/z columns: {', '.join(header)}")
    pts = table[:, [idx["x"], idx["y"], idx["z"]]]
    rgb = [_find(header, c) for c in (_RED, _GREEN, _BLUE)]
    colors = _channels_to_uint8([table[:, idx[c]] for c in rgb]) if None not in rgb else None  # type: ignore[index]
    iname = _find(header, _INTENSITY_NAMES)
    intensity = table[:, idx[iname]].astype(np.float32) if iname else None
    return _Raw(pts, fmt, colors=colors, intensity=intensity, meta=meta)


# ----------------------------------------------------------------------------------------------
# NPY / NPZ
# ----------------------------------------------------------------------------------------------


def _npy_header(f: IO[bytes]) -> tuple[tuple[int, ...], bool, np.dtype]:
    fmt = np.lib.format
    try:
        version = fmt.read_magic(f)
        if version == (1, 0):
            return fmt.read_array_header_1_0(f)
        if version == (2, 0):
            return fmt.read_array_header_2_0(f)
        return fmt._read_array_header(f, version)  # type: ignore[attr-defined]
    except Exception as err:  # numpy raises ValueError / SyntaxError on garbage headers
        raise _Bad(f"not a valid .npy array ({str(err).splitlines()[0] if str(err) else type(err).__name__})") from None


def _read_npy_stream(f: IO[bytes], available: int, what: str) -> np.ndarray:
    """Read one array after checking the header's byte count against ``available``."""
    start = f.tell()
    shape, fortran, dtype = _npy_header(f)
    if dtype.hasobject:
        raise _Bad(f"{what} holds Python objects (pickle), which are not read")
    count = math.prod(shape)
    _check_bytes(available - (f.tell() - start), count * dtype.itemsize, f"a {shape} {dtype} array")
    data = f.read(count * dtype.itemsize)
    arr = np.frombuffer(data, dtype=dtype, count=count)
    return arr.reshape(shape, order="F" if fortran else "C")


def _points_from_array(arr: np.ndarray, what: str) -> tuple[np.ndarray, tuple[int, int] | None]:
    if arr.dtype.names is not None or not np.issubdtype(arr.dtype, np.number):
        raise _Bad(f"{what} has dtype {arr.dtype}, expected numbers")
    if arr.ndim == 2 and arr.shape[1] == 3:
        return arr.astype(np.float64, copy=False), None
    if arr.ndim == 3 and arr.shape[2] == 3:
        h, w = arr.shape[:2]
        return arr.reshape(h * w, 3).astype(np.float64, copy=False), (h, w)
    raise _Bad(f"{what} has shape {arr.shape}, expected (N, 3) or an organized (H, W, 3)")


def _read_npy(path: Path) -> _Raw:
    with open(path, "rb") as f:
        arr = _read_npy_stream(f, path.stat().st_size, "the array")
    pts, shape = _points_from_array(arr, "the array")
    return _Raw(pts, "npy (organized)" if shape else "npy", organized_shape=shape)


def _read_npz(path: Path) -> _Raw:
    try:
        zf = zipfile.ZipFile(path)
    except zipfile.BadZipFile:
        raise _Bad("not a valid .npz (zip) archive") from None
    with zf:
        infos = {i.filename[:-4]: i for i in zf.infolist() if i.filename.endswith(".npy")}
        if not infos:
            raise _Bad("the .npz archive holds no arrays")

        def load(key: str) -> np.ndarray:
            with zf.open(infos[key]) as f:
                return _read_npy_stream(f, infos[key].file_size, f"array {key!r}")

        key = "points" if "points" in infos else None
        if key is None:
            for k in infos:
                with zf.open(infos[k]) as f:
                    shape, _, dtype = _npy_header(f)
                if (len(shape) == 2 and shape[1] == 3) or (len(shape) == 3 and shape[2] == 3):
                    if k not in ("colors", "colours", "rgb"):
                        key = k
                        break
            if key is None:
                raise _Bad(f"no 'points' array and no (N, 3) / (H, W, 3) array among: {', '.join(infos)}")
        pts, shape = _points_from_array(load(key), f"array {key!r}")
        n = len(pts)
        colors = intensity = None
        ckey = next((k for k in ("colors", "colours", "rgb") if k in infos), None)
        if ckey is not None:
            c = load(ckey)
            if c.size != n * 3:
                raise _Bad(f"array {ckey!r} has shape {c.shape}, expected {n} colours")
            c = c.reshape(n, 3)
            colors = _channels_to_uint8([c[:, 0], c[:, 1], c[:, 2]])
        if "intensity" in infos:
            i = load("intensity")
            if i.size != n:
                raise _Bad(f"array 'intensity' has {i.size} values for {n} points")
            intensity = i.reshape(n).astype(np.float32)
    fmt = "npz (organized)" if shape else "npz"
    return _Raw(pts, fmt, colors=colors, intensity=intensity, organized_shape=shape, meta={"npz_key": key})


# ----------------------------------------------------------------------------------------------
# LAS / LAZ
# ----------------------------------------------------------------------------------------------


def _read_las(path: Path) -> _Raw:
    try:
        import laspy
    except ImportError:
        raise _Bad("reading LAS/LAZ needs laspy (pip install 'laspy[lazrs]')") from None
    size = path.stat().st_size
    backends = laspy.LazBackend.detect_available()
    try:
        with laspy.open(str(path), laz_backend=backends) as reader:
            hdr = reader.header
            n = int(hdr.point_count)
            rec = int(hdr.point_format.size)
            compressed = bool(hdr.are_points_compressed)
            if compressed and not backends:
                raise _Bad("LAZ (compressed) points but no LAZ backend is installed (pip install 'laspy[lazrs]')")
            avail = size - int(hdr.offset_to_point_data)
            if not compressed:
                _check_bytes(avail, n * rec, f"{n:,} points")
            elif n * rec > 200 * max(avail, 0) + (1 << 20):
                raise _Bad(f"truncated or corrupt LAZ: {n:,} points cannot come from {avail:,} bytes")
            las = reader.read()
    except _Bad:
        raise
    except Exception as err:  # laspy raises many types (LaspyException, ValueError, struct.error, ...)
        msg = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise _Bad(f"cannot read LAS/LAZ: {msg}") from None
    if len(las.points) != n:
        raise _Bad(f"truncated: the header promises {n:,} points but {len(las.points):,} were read")
    pts = np.column_stack([np.asarray(las.x, np.float64), np.asarray(las.y, np.float64), np.asarray(las.z, np.float64)])
    dims = set(las.point_format.dimension_names)
    colors = None
    if {"red", "green", "blue"} <= dims:
        colors = _channels_to_uint8([np.asarray(las.red), np.asarray(las.green), np.asarray(las.blue)])
    intensity = np.asarray(las.intensity, dtype=np.float32) if "intensity" in dims else None
    version = f"{hdr.version.major}.{hdr.version.minor}"
    meta = {"las_version": version, "point_format": int(hdr.point_format.id),
            "scales": [float(s) for s in hdr.scales], "offsets": [float(o) for o in hdr.offsets]}
    kind = "laz" if compressed else "las"
    return _Raw(pts, f"{kind} {version} (point format {hdr.point_format.id})", colors=colors,
                intensity=intensity, meta=meta)


# ----------------------------------------------------------------------------------------------
# load_scan
# ----------------------------------------------------------------------------------------------

_READERS: dict[str, Callable[[Path], _Raw]] = {
    ".ply": _read_ply,
    ".pcd": _read_pcd,
    ".xyz": _read_text,
    ".txt": _read_text,
    ".csv": _read_text,
    ".npy": _read_npy,
    ".npz": _read_npz,
    ".las": _read_las,
    ".laz": _read_las,
}
SCAN_SUFFIXES: tuple[str, ...] = tuple(_READERS)
"""File suffixes ``load_scan`` reads."""


def load_scan(path: str | os.PathLike, units: str = "auto") -> Scan:
    """Read a point-cloud file into a :class:`Scan` in millimetres.

    Args:
        path: A ``.ply``, ``.pcd``, ``.xyz``/``.txt``/``.csv``, ``.npy``, ``.npz``, ``.las`` or
            ``.laz`` file.
        units: The file's length unit: ``'auto'`` (default: a largest bounding-box side below
            ``AUTO_METRES_BELOW`` means metres, else millimetres) or a key of ``UNITS``
            (``'mm'``, ``'m'``, ``'cm'``, ``'um'``...). The choice and its reason are recorded in
            ``Scan.units_in_file``, ``scale_to_mm`` and ``units_reason``.

    Returns:
        A frozen ``Scan``: (N, 3) float64 mm points with the NaN/inf points dropped
        (``n_input``, ``n_nonfinite``), colours (N, 3) uint8 and intensity (N,) float32 when the
        file has them, and for organized files (PCD with HEIGHT > 1, (H, W, 3) NPY/NPZ) the grid
        shape and each point's row-major ``pixel_index``.

    Raises:
        ScanLoadError: One line ``"<path>: <problem>"`` for a missing file, a directory, an
            unknown suffix, a garbled header, truncated data, text where numbers belong, an empty
            or all-NaN cloud, corrupt compressed data, or a LAZ file without a backend.
        ValueError: For an unknown ``units`` name (a caller error, not a file problem).
    """
    if units != "auto" and units not in UNITS:
        raise ValueError(f"units must be 'auto' or one of {', '.join(UNITS)}, got {units!r}")
    p = Path(path)
    if not p.exists():
        raise ScanLoadError(f"{p}: no such file")
    if p.is_dir():
        raise ScanLoadError(f"{p}: is a directory, not a scan file")
    ext = p.suffix.lower()
    reader = _READERS.get(ext)
    if reader is None:
        raise ScanLoadError(f"{p}: unknown scan format {ext or '(no suffix)'!r} (expected {', '.join(SCAN_SUFFIXES)})")
    try:
        raw = reader(p)
    except _Bad as err:
        raise ScanLoadError(f"{p}: {err}") from None
    except MemoryError:
        raise ScanLoadError(f"{p}: not enough memory to read it") from None
    except OSError as err:
        raise ScanLoadError(f"{p}: {err.strerror or err}") from None
    except Exception as err:  # a malformed file must never surface as a traceback
        msg = str(err).splitlines()[0] if str(err) else ""
        raise ScanLoadError(f"{p}: cannot read it ({type(err).__name__}: {msg})") from err
    return _finish(p, raw, units)


def _finish(path: Path, raw: _Raw, units: str) -> Scan:
    """Drop non-finite points, decide units, scale to mm and build the ``Scan``."""
    pts = raw.points
    n_input = len(pts)
    if n_input == 0:
        raise ScanLoadError(f"{path}: no points (empty cloud)")
    pts = np.asarray(pts, dtype=np.float64)
    if np.isfinite(pts).all():  # fast path: one pass over the flat array
        finite = None
        n_ok = n_input
    else:
        # per-column tests: ~6x faster than isfinite(pts).all(axis=1) on an (N, 3) array
        finite = np.isfinite(pts[:, 0]) & np.isfinite(pts[:, 1]) & np.isfinite(pts[:, 2])
        n_ok = int(np.count_nonzero(finite))
    if n_ok == 0:
        raise ScanLoadError(f"{path}: all {n_input:,} points are NaN/inf")
    colors, intensity, pixel_index = raw.colors, raw.intensity, None
    if finite is not None:
        keep = np.flatnonzero(finite)
        pts = pts.take(keep, axis=0)  # take: ~4x faster than boolean row indexing
        colors = None if colors is None else colors.take(keep, axis=0)
        intensity = None if intensity is None else intensity.take(keep)
        if raw.organized_shape is not None:
            pixel_index = keep.astype(np.int64, copy=False)
    elif raw.organized_shape is not None:
        pixel_index = np.arange(n_input, dtype=np.int64)
    unit, scale, reason = _decide_units(pts, units)
    if scale != 1.0:  # in place when the reader's array is ours to change (np.frombuffer views are not)
        pts = np.multiply(pts, scale, out=pts) if pts.flags.writeable else pts * scale
    pts = np.ascontiguousarray(pts)
    return Scan(
        points=pts,
        path=path,
        format=raw.format,
        organized_shape=raw.organized_shape,
        pixel_index=pixel_index,
        colors=None if colors is None else np.ascontiguousarray(colors, dtype=np.uint8),
        intensity=None if intensity is None else np.ascontiguousarray(intensity, dtype=np.float32),
        n_input=n_input,
        n_nonfinite=n_input - n_ok,
        units_in_file=unit,
        units_reason=reason,
        scale_to_mm=scale,
        meta=raw.meta,
    )
