"""PLY: ascii, binary_little_endian and binary_big_endian vertex clouds (other elements skipped).

``read_ply`` takes x/y/z (any scalar type), colour (``red green blue`` and variants) and intensity
from the ``vertex`` element; fixed-size elements before it are skipped by their byte size, and
every byte count is checked against the file size before a buffer is allocated. ``write_ply``
writes binary little endian (or ascii) float32/float64 x/y/z plus optional colour and intensity.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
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

__all__ = ["read_ply", "write_ply"]

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


@dataclass
class _PlyElement:
    name: str
    count: int
    props: list[tuple[str, str]] = field(default_factory=list)  # (name, numpy type code)
    lists: list[str] = field(default_factory=list)  # names of list properties


def read_ply(path: Path) -> Raw:
    """Read the ``vertex`` element of a PLY file.

    Args:
        path: The ``.ply`` file.

    Returns:
        ``Raw`` with (N, 3) float64 file-unit points, colours and intensity when present.

    Raises:
        FormatError: A missing magic or ``end_header``, a garbled header line, no x/y/z, list
            properties on the vertices, or fewer bytes / data lines than the header promises.
    """
    size = path.stat().st_size
    with open(path, "rb") as f:
        first = f.readline(16).rstrip(b"\r\n")
        if first != b"ply":
            raise FormatError(f"not a PLY file (first line is {snippet(first)}, expected 'ply')")
        lines = read_header_lines(f, lambda s: s.strip() == "end_header")
        if not lines or lines[-1].strip() != "end_header":
            raise FormatError("garbled PLY header: no 'end_header' line")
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
                        raise FormatError(f"unknown PLY format {fmt!r} (header line {no})")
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
                raise FormatError(f"garbled PLY header line {no}: {snippet(line)}") from None
        if fmt is None:
            raise FormatError("garbled PLY header: no 'format' line")
        vi = next((i for i, e in enumerate(elements) if e.name == "vertex"), None)
        if vi is None:
            raise FormatError("PLY header has no 'element vertex'")
        vert = elements[vi]
        names = [p[0] for p in vert.props]
        xyz = tuple(find_name(names, (c,)) for c in "xyz")
        if None in xyz:
            raise FormatError("no x/y/z vertex properties in the PLY header")
        n = vert.count
        meta: dict[str, Any] = {
            "ply_format": fmt,
            "vertex_properties": names + vert.lists,
            "elements": {e.name: e.count for e in elements},
        }

        if fmt == "ascii":
            return _read_ply_ascii(f, path, lines, elements, vi, xyz, meta)  # type: ignore[arg-type]

        # binary: skip the fixed-size elements before the vertices, then one structured read
        endian = "<" if fmt == "binary_little_endian" else ">"
        offset = data_offset
        for e in elements[:vi]:
            if e.lists:
                raise FormatError(f"cannot skip element {e.name!r} with list properties before the vertices")
            offset += e.count * np.dtype([(f"p{k}", endian + t) for k, (_, t) in enumerate(e.props)]).itemsize
        if vert.lists:
            raise FormatError(f"vertex list properties ({', '.join(vert.lists)}) are not supported")
        # positional field keys (a header may repeat a name); a name reads its first property
        dt = np.dtype([(f"f{k}", endian + t) for k, (_, t) in enumerate(vert.props)])
        key_of: dict[str, str] = {}
        for k, (pname, _) in enumerate(vert.props):
            key_of.setdefault(pname, f"f{k}")
        check_bytes(size - offset, n * dt.itemsize, f"{n:,} vertices")
        rec = np.fromfile(path, dtype=dt, count=n, offset=offset)
        if len(rec) != n:
            raise FormatError(f"truncated: read {len(rec):,} of {n:,} vertices")
    get = lambda name: rec[key_of[name]]  # noqa: E731
    return _ply_fields_to_raw(get, names, xyz, n, f"ply ({fmt})", meta)  # type: ignore[arg-type]


def _ply_fields_to_raw(
    get: Callable[[str], np.ndarray],
    names: list[str],
    xyz: tuple[str, str, str],
    n: int,
    fmt: str,
    meta: dict[str, Any],
) -> Raw:
    pts = xyz_from_fields(get, xyz, n)
    rgb = [find_name(names, c) for c in (RED, GREEN, BLUE)]
    colors = channels_to_uint8([get(c) for c in rgb]) if None not in rgb else None  # type: ignore[arg-type]
    iname = find_name(names, INTENSITY_NAMES)
    intensity = np.asarray(get(iname), dtype=np.float32) if iname else None
    return Raw(pts, fmt, colors=colors, intensity=intensity, meta=meta)


def _read_ply_ascii(
    f: IO[bytes],
    path: Path,
    header: list[str],
    elements: list[_PlyElement],
    vi: int,
    xyz: tuple[str, str, str],
    meta: dict[str, Any],
) -> Raw:
    vert = elements[vi]
    if vert.lists:
        raise FormatError(f"vertex list properties ({', '.join(vert.lists)}) are not supported")
    text = f.read().decode("latin-1")
    rows, nos = data_lines(text, len(header) + 2, comments=False)
    skip = sum(e.count for e in elements[:vi])
    n = vert.count
    if len(rows) < skip + n:
        have = lines_word(len(rows) - skip)
        raise FormatError(f"truncated: the header promises {n:,} vertices but the file has only {have}")
    table = parse_table(rows[skip : skip + n], nos[skip : skip + n], len(vert.props))
    names = [p[0] for p in vert.props]
    col = {name: k for k, name in reversed(list(enumerate(names)))}
    types = {name: t for name, t in reversed(vert.props)}  # a repeated name reads its first property

    def get(name: str) -> np.ndarray:
        return table[:, col[name]].astype(types[name])  # the declared type, as a binary file holds it

    return _ply_fields_to_raw(get, names, xyz, n, "ply (ascii)", meta)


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
    pts = as_xyz(points)
    n = len(pts)
    cols = as_colors(colors, n)
    inten = as_intensity(intensity, n)
    dt = coordinate_dtype(dtype)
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
    with atomic_write(path) as f:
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
