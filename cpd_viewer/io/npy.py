"""NPY / NPZ: an (N, 3) array or an organized (H, W, 3) grid with NaN holes.

The ``.npy`` header is read first and its byte count checked against the file (or the archive
member) before the data is read; object (pickle) arrays are refused. In an ``.npz`` the points are
the ``points`` array, else the first (N, 3) / (H, W, 3) array; ``colors`` (or ``colours``,
``rgb``) and ``intensity`` arrays are read when present.
"""

from __future__ import annotations

import math
import os
import zipfile
from pathlib import Path
from typing import IO

import numpy as np
import numpy.typing as npt

from cpd_viewer.atomic import atomic_write
from cpd_viewer.errors import one_line
from cpd_viewer.io._common import FormatError, Raw, channels_to_uint8, check_bytes

__all__ = ["read_npy", "read_npz", "write_npy", "write_npz"]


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
        raise FormatError(f"not a valid .npy array ({one_line(err)})") from None


def _read_npy_stream(f: IO[bytes], available: int, what: str) -> np.ndarray:
    """Read one array after checking the header's byte count against ``available``."""
    start = f.tell()
    shape, fortran, dtype = _npy_header(f)
    if dtype.hasobject:
        raise FormatError(f"{what} holds Python objects (pickle), which are not read")
    count = math.prod(shape)
    check_bytes(available - (f.tell() - start), count * dtype.itemsize, f"a {shape} {dtype} array")
    data = f.read(count * dtype.itemsize)
    arr = np.frombuffer(data, dtype=dtype, count=count)
    return arr.reshape(shape, order="F" if fortran else "C")


def _points_from_array(arr: np.ndarray, what: str) -> tuple[np.ndarray, tuple[int, int] | None]:
    if arr.dtype.names is not None or not np.issubdtype(arr.dtype, np.number):
        raise FormatError(f"{what} has dtype {arr.dtype}, expected numbers")
    if arr.ndim == 2 and arr.shape[1] == 3:
        return arr.astype(np.float64, copy=False), None
    if arr.ndim == 3 and arr.shape[2] == 3:
        h, w = arr.shape[:2]
        return arr.reshape(h * w, 3).astype(np.float64, copy=False), (h, w)
    raise FormatError(f"{what} has shape {arr.shape}, expected (N, 3) or an organized (H, W, 3)")


def read_npy(path: Path) -> Raw:
    """Read an ``.npy`` (N, 3) array or organized (H, W, 3) grid.

    Raises:
        FormatError: A garbled header, a pickle, a wrong shape or dtype, or truncated data.
    """
    with open(path, "rb") as f:
        arr = _read_npy_stream(f, path.stat().st_size, "the array")
    pts, shape = _points_from_array(arr, "the array")
    return Raw(pts, "npy (organized)" if shape else "npy", organized_shape=shape)


def read_npz(path: Path) -> Raw:
    """Read the points (plus ``colors``/``intensity``) of an ``.npz`` archive.

    Raises:
        FormatError: Not a zip archive, no points array, a member as ``read_npy`` refuses it, or
            colour/intensity arrays of another length than the points.
    """
    try:
        zf = zipfile.ZipFile(path)
    except zipfile.BadZipFile:
        raise FormatError("not a valid .npz (zip) archive") from None
    with zf:
        infos = {i.filename[:-4]: i for i in zf.infolist() if i.filename.endswith(".npy")}
        if not infos:
            raise FormatError("the .npz archive holds no arrays")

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
                raise FormatError(f"no 'points' array and no (N, 3) / (H, W, 3) array among: {', '.join(infos)}")
        pts, shape = _points_from_array(load(key), f"array {key!r}")
        n = len(pts)
        colors = intensity = None
        ckey = next((k for k in ("colors", "colours", "rgb") if k in infos), None)
        if ckey is not None:
            c = load(ckey)
            if c.size != n * 3:
                raise FormatError(f"array {ckey!r} has shape {c.shape}, expected {n} colours")
            c = c.reshape(n, 3)
            colors = channels_to_uint8([c[:, 0], c[:, 1], c[:, 2]])
        if "intensity" in infos:
            i = load("intensity")
            if i.size != n:
                raise FormatError(f"array 'intensity' has {i.size} values for {n} points")
            intensity = i.reshape(n).astype(np.float32)
    fmt = "npz (organized)" if shape else "npz"
    return Raw(pts, fmt, colors=colors, intensity=intensity, organized_shape=shape, meta={"npz_key": key})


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
    with atomic_write(path) as f:
        np.save(f, arr, allow_pickle=False)
    return Path(path)


def write_npz(path: str | os.PathLike, **arrays: npt.ArrayLike) -> Path:
    """Write named arrays as an uncompressed ``.npz``, atomically.

    ``load_scan`` reads ``points`` ((N, 3) or (H, W, 3)), ``colors`` and ``intensity`` from it.

    Returns:
        The path written.
    """
    with atomic_write(path) as f:
        np.savez(f, **{k: np.asarray(v) for k, v in arrays.items()})
    return Path(path)
