"""Scan files in and out: the only module that parses point-cloud files.

Readers (``load_scan``) return a :class:`~cpd_viewer.scan.Scan` in millimetres with the NaN/inf
points dropped and counted; writers (``write_ply``, ``write_pcd``, ``write_npy``, ``write_npz``,
``save_scan``) are atomic: they write a temporary file in the target directory and
``os.replace`` it, so a reader never sees a half-written file.

Formats: PLY (ascii, binary little/big endian), PCD (ascii, binary, binary_compressed; organized
clouds), XYZ/TXT/CSV, NPY, NPZ, LAS/LAZ (laspy). Plain numpy; laspy is imported only for LAS/LAZ.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO

import numpy as np
import numpy.typing as npt

from cpd_viewer.scan import Scan

__all__ = [
    "save_scan",
    "write_npy",
    "write_npz",
    "write_pcd",
    "write_ply",
]

# ----------------------------------------------------------------------------------------------
# writers
# ----------------------------------------------------------------------------------------------


@contextmanager
def _atomic_write(path: str | os.PathLike) -> Iterator[IO[bytes]]:
    """Open a temporary file beside ``path`` for binary writing; ``os.replace`` it on success.

    On any error the temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file normal permissions
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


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
