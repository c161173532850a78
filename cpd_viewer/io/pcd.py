"""PCD (PCL's Point Cloud Data, v0.5-0.7): ``DATA ascii``, ``binary`` and ``binary_compressed``.

``read_pcd`` keeps organized clouds (``HEIGHT > 1``) as their grid, unpacks PCL's packed
``rgb``/``rgba`` (float or uint32 bits) and separate ``r g b`` fields, and checks every byte count
(and the compressed block's possible expansion) before it allocates. ``write_pcd`` writes v0.7
``binary`` (little endian) or ``ascii``, organized grids with their NaN pixels kept as PCL does.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
import numpy.typing as npt

from cpd_viewer.atomic import atomic_write
from cpd_viewer.io._common import (
    BLUE,
    GREEN,
    INTENSITY_NAMES,
    RED,
    FormatError,
    Raw,
    as_colors,
    as_intensity,
    as_xyz,
    channels_to_uint8,
    check_bytes,
    coordinate_dtype,
    data_lines,
    find_name,
    lines_word,
    parse_table,
    read_header_lines,
    snippet,
    xyz_from_fields,
)
from cpd_viewer.io.lzf import lzf_decompress

__all__ = ["read_pcd", "write_pcd"]

_MAX_COUNT = 1 << 16
"""Values per field a PCD header may declare (PCL's largest descriptors, e.g. VFH, hold 308)."""
_PCD_KEYS = ("VERSION", "FIELDS", "COLUMNS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")


def _pcd_dtype(t: str, size: int) -> np.dtype:
    code = {"F": "f", "I": "i", "U": "u"}.get(t.upper())
    if code is None or (code == "f" and size not in (2, 4, 8)) or (code != "f" and size not in (1, 2, 4, 8)):
        raise FormatError(f"unsupported PCD field type {t} of size {size}")
    return np.dtype(f"<{code}{size}")


def pack_rgb(cols: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 -> (N,) uint32 ``0x00RRGGBB`` (PCL's packed ``rgb``)."""
    c = cols.astype(np.uint32)
    return (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]


def unpack_rgb(packed: np.ndarray) -> np.ndarray:
    """PCL packed ``rgb``/``rgba`` (float32 or uint32 bits, ``0xAARRGGBB``) -> (N, 3) uint8."""
    p = np.ascontiguousarray(packed).reshape(-1)
    if p.dtype.itemsize != 4:
        p = p.astype(np.uint32)
    u = p.view(np.uint32)
    return np.stack([(u >> 16) & 0xFF, (u >> 8) & 0xFF, u & 0xFF], axis=1).astype(np.uint8)


# ----------------------------------------------------------------------------------------------
# reading
# ----------------------------------------------------------------------------------------------


@dataclass
class _PcdHeader:
    """A checked PCD header: field layout, point count, grid shape and where the data starts."""

    data: str  # 'ascii' | 'binary' | 'binary_compressed'
    keys: list[str]  # unique lower-case field names (PCL repeats the '_' padding fields)
    base: list[np.dtype]  # scalar type of each field
    counts: list[int]  # values per field
    width: int
    height: int
    npts: int
    n_lines: int  # header lines (the data's first line number is n_lines + 1)
    data_offset: int  # byte offset of the data
    meta: dict[str, Any]

    @property
    def record(self) -> np.dtype:
        """One point's structured dtype (binary layout)."""
        return np.dtype(
            [(k, b) if c == 1 else (k, b, (c,)) for k, b, c in zip(self.keys, self.base, self.counts, strict=True)]
        )


def _parse_pcd_header(f: IO[bytes]) -> _PcdHeader:
    lines = read_header_lines(f, lambda s: s.strip().upper().startswith("DATA"))
    data_offset = f.tell()
    hdr: dict[str, list[str]] = {}
    for no, line in enumerate(lines, start=1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        key = parts[0].upper()
        if key not in _PCD_KEYS:
            raise FormatError(f"not a PCD header (line {no}: {snippet(line)})")
        hdr[key] = parts[1:]
    if "DATA" not in hdr:
        if "FIELDS" not in hdr and "COLUMNS" not in hdr:
            raise FormatError("not a PCD file (no FIELDS and no DATA line in the header)")
        raise FormatError("garbled PCD header: no DATA line")
    names = hdr.get("FIELDS") or hdr.get("COLUMNS")
    if not names:
        raise FormatError("garbled PCD header: no FIELDS line")
    data = (hdr["DATA"] or [""])[0].lower()
    if data not in ("ascii", "binary", "binary_compressed"):
        raise FormatError(f"unknown PCD DATA type {data!r} (expected ascii, binary or binary_compressed)")
    nf = len(names)
    try:
        sizes = [int(s) for s in hdr["SIZE"]] if "SIZE" in hdr else [4] * nf
        types = hdr.get("TYPE", ["F"] * nf)
        counts = [int(c) for c in hdr["COUNT"]] if "COUNT" in hdr else [1] * nf
        width = int(hdr["WIDTH"][0]) if "WIDTH" in hdr else None
        height = int(hdr["HEIGHT"][0]) if "HEIGHT" in hdr else 1
        npts = int(hdr["POINTS"][0]) if "POINTS" in hdr else None
    except (ValueError, IndexError):
        raise FormatError("garbled PCD header: SIZE/COUNT/WIDTH/HEIGHT/POINTS must be integers") from None
    if data != "ascii" and ("SIZE" not in hdr or "TYPE" not in hdr):
        raise FormatError("garbled PCD header: binary data needs SIZE and TYPE lines")
    if not (len(sizes) == len(types) == len(counts) == nf):
        raise FormatError(
            f"garbled PCD header: {nf} FIELDS but {len(sizes)} SIZE, {len(types)} TYPE, {len(counts)} COUNT"
        )
    if width is None:
        if npts is None:
            raise FormatError("garbled PCD header: no WIDTH and no POINTS")
        width, height = npts, 1
    if npts is None:
        npts = width * height
    if min(width, height, npts) < 0 or min(counts) < 1:
        raise FormatError("garbled PCD header: negative WIDTH/HEIGHT/POINTS or COUNT < 1")
    if max(counts) > _MAX_COUNT:
        raise FormatError(f"garbled PCD header: COUNT {max(counts):,} (at most {_MAX_COUNT:,} values per field)")
    if width * height != npts:
        raise FormatError(f"garbled PCD header: WIDTH x HEIGHT = {width} x {height} but POINTS {npts}")
    lower = [n.lower() for n in names]
    for c in "xyz":
        if c not in lower or counts[lower.index(c)] != 1:
            raise FormatError("no x/y/z fields in the PCD header")
    keys: list[str] = []
    seen: set[str] = set()  # a set: a header may list thousands of padding fields
    for i, nm in enumerate(lower):
        keys.append(nm if nm not in seen else f"{nm}#{i}")
        seen.add(keys[-1])
    meta: dict[str, Any] = {
        "pcd_fields": names,
        "pcd_version": " ".join(hdr.get("VERSION", [])),
        "viewpoint": " ".join(hdr.get("VIEWPOINT", [])),
    }
    base = [_pcd_dtype(t, s) for t, s in zip(types, sizes, strict=True)]
    return _PcdHeader(data, keys, base, counts, width, height, npts, len(lines), data_offset, meta)


def _decode_binary(path: Path, size: int, h: _PcdHeader) -> Callable[[str], np.ndarray]:
    dt = h.record
    check_bytes(size - h.data_offset, h.npts * dt.itemsize, f"{h.npts:,} points")
    rec = np.fromfile(path, dtype=dt, count=h.npts, offset=h.data_offset)
    if len(rec) != h.npts:
        raise FormatError(f"truncated: read {len(rec):,} of {h.npts:,} points")
    return lambda k: rec[k]


def _decode_compressed(f: IO[bytes], size: int, h: _PcdHeader) -> Callable[[str], np.ndarray]:
    npts, need = h.npts, h.npts * h.record.itemsize
    check_bytes(size - h.data_offset, 8, "a compressed-block header")
    csize, usize = (int(v) for v in np.frombuffer(f.read(8), dtype="<u4"))
    check_bytes(size - h.data_offset - 8, csize, "a compressed block")
    if usize != need:
        raise FormatError(
            f"corrupt compressed PCD: block decompresses to {usize:,} bytes, "
            f"the header needs {need:,} for {npts:,} points"
        )
    if need > 100 * csize + 1024:  # LZF expands at most ~88x: the header count is impossible
        raise FormatError(f"corrupt compressed PCD: {npts:,} points cannot come from {csize:,} compressed bytes")
    try:
        raw = lzf_decompress(f.read(csize), usize) if usize else b""
    except ValueError as err:
        raise FormatError(f"corrupt compressed PCD data: {err}") from None
    # binary_compressed stores each field for all points in turn (column-major)
    cols: dict[str, np.ndarray] = {}
    off = 0
    for k, b, c in zip(h.keys, h.base, h.counts, strict=True):
        arr = np.frombuffer(raw, dtype=b, count=npts * c, offset=off)
        cols[k] = arr.reshape(npts, c) if c > 1 else arr
        off += npts * b.itemsize * c
    return cols.__getitem__


def _decode_ascii(f: IO[bytes], h: _PcdHeader) -> Callable[[str], np.ndarray]:
    npts, counts = h.npts, h.counts
    text = f.read().decode("latin-1")
    rows, nos = data_lines(text, h.n_lines + 1, comments=False)
    if len(rows) < npts:
        raise FormatError(
            f"truncated: the header promises {npts:,} points but the file has only {lines_word(len(rows))}"
        )
    if len(rows) > npts:
        h.meta["ignored_trailing_lines"] = len(rows) - npts
    table = parse_table(rows[:npts], nos[:npts], sum(counts))
    starts = np.cumsum([0] + counts)
    tcols: dict[str, np.ndarray] = {}
    for i, k in enumerate(h.keys):
        v = table[:, starts[i] : starts[i + 1]]
        v = v[:, 0] if counts[i] == 1 else v
        if k in ("rgb", "rgba") and counts[i] == 1 and h.base[i].itemsize == 4:
            # ASCII packed colour: PCL writes the uint32 bits as an integer; else float bits
            ok = np.isfinite(v)
            if ok.all() and (v == np.floor(v)).all() and (v >= 0).all() and (v < 2**32).all():
                v = v.astype(np.uint32)
            else:
                v = v.astype(np.float32)
        else:
            v = v.astype(h.base[i])  # the declared type (F 4 -> float32), as binary data holds it
        tcols[k] = v
    return tcols.__getitem__


def read_pcd(path: Path) -> Raw:
    """Read a PCD file (any of the three DATA kinds).

    Args:
        path: The ``.pcd`` file.

    Returns:
        ``Raw`` with the (N, 3) file-unit points (NaN pixels kept), colours and intensity when
        present, and ``organized_shape = (HEIGHT, WIDTH)`` when ``HEIGHT > 1``.

    Raises:
        FormatError: Not a PCD header, inconsistent FIELDS/SIZE/TYPE/COUNT/WIDTH/HEIGHT/POINTS, no
            x/y/z, fewer bytes or lines than promised, or a corrupt compressed block.
    """
    size = path.stat().st_size
    with open(path, "rb") as f:
        h = _parse_pcd_header(f)
        get: Callable[[str], np.ndarray]
        if h.data == "binary":
            get = _decode_binary(path, size, h)
        elif h.data == "binary_compressed":
            get = _decode_compressed(f, size, h)
        else:
            get = _decode_ascii(f, h)
    keys, counts = h.keys, h.counts
    pts = xyz_from_fields(get, ("x", "y", "z"), h.npts)
    colors = None
    packed = next((k for k in ("rgb", "rgba") if k in keys and counts[keys.index(k)] == 1), None)
    if packed is not None:
        colors = unpack_rgb(get(packed))
    else:
        rgb = [find_name(keys, c) for c in (RED, GREEN, BLUE)]
        if None not in rgb:
            colors = channels_to_uint8([get(c) for c in rgb])  # type: ignore[arg-type]
    iname = find_name(keys, INTENSITY_NAMES)
    intensity = None
    if iname is not None and counts[keys.index(iname)] == 1:
        intensity = np.asarray(get(iname), dtype=np.float32)
    organized = (h.height, h.width) if h.height > 1 else None
    return Raw(pts, f"pcd ({h.data})", colors=colors, intensity=intensity, organized_shape=organized, meta=h.meta)


# ----------------------------------------------------------------------------------------------
# writing
# ----------------------------------------------------------------------------------------------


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
    pts = as_xyz(pts)
    n = len(pts)
    cols = None if colors is None else as_colors(np.asarray(colors).reshape(n, -1), n)
    inten = None if intensity is None else as_intensity(np.asarray(intensity).reshape(-1), n)
    dt = coordinate_dtype(dtype)

    # (name, SIZE, TYPE, numpy type) per field
    spec = [(c, dt.itemsize, "F", "<" + dt.str[1:]) for c in "xyz"]
    if cols is not None:
        spec.append(("rgb", 4, "U", "<u4"))
    if inten is not None:
        spec.append(("intensity", 4, "F", "<f4"))
    names = [name for name, _, _, _ in spec]
    sizes = [size for _, size, _, _ in spec]
    types = [t for _, _, t, _ in spec]
    fields = [(name, np_t) for name, _, _, np_t in spec]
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
    with atomic_write(path) as f:
        f.write(header.encode("ascii") + b"\n")
        if binary:
            rec = np.empty(n, dtype=np.dtype(fields))
            rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
            if cols is not None:
                rec["rgb"] = pack_rgb(cols)
            if inten is not None:
                rec["intensity"] = inten
            f.write(rec.tobytes())
        elif n:
            fmts = ["%.9g" if dt == np.float32 else "%.17g"] * 3
            blocks = [pts.astype(dt).astype(np.float64)]
            if cols is not None:
                fmts.append("%d")
                blocks.append(pack_rgb(cols).astype(np.float64).reshape(-1, 1))
            if inten is not None:
                fmts.append("%.9g")
                blocks.append(inten.astype(np.float64).reshape(-1, 1))
            np.savetxt(f, np.hstack(blocks), fmt=fmts, delimiter=" ")
    return Path(path)
