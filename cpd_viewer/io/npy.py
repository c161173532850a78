"""NPY / NPZ: an (N, 3) array or an organized (H, W, 3) grid with NaN holes.

The ``.npy`` header is read first and its byte count checked against the file (or the archive
member) before the data is read; object (pickle) arrays are refused. In an ``.npz`` the points are
the ``points`` array, else the first (N, 3) / (H, W, 3) array; ``colors`` (or ``colours``,
``rgb``) and ``intensity`` arrays are read when present.
"""

from __future__ import annotations

import math
import os
import struct
import zipfile
import zlib
from pathlib import Path
from typing import IO

import numpy as np
import numpy.typing as npt

from cpd_viewer.atomic import atomic_write
from cpd_viewer.errors import one_line
from cpd_viewer.io._common import FormatError, Raw, channels_to_uint8, check_bytes

__all__ = ["read_npy", "read_npz", "write_npy", "write_npz"]


_ZIP_ERRORS = (zipfile.BadZipFile, zipfile.LargeZipFile, zlib.error, EOFError, NotImplementedError, RuntimeError,
               struct.error)  # fmt: skip
"""What ``zipfile`` raises on a damaged archive (bad magic or CRC, broken deflate stream, an
unsupported compression or encryption flag, a short header)."""
_STREAM_ERRORS = (zipfile.BadZipFile, zlib.error, EOFError)
"""What reading an archive member can raise while its ``.npy`` header is parsed."""


def _npy_header(f: IO[bytes]) -> tuple[tuple[int, ...], bool, np.dtype]:
    """(shape, fortran_order, dtype) of the ``.npy`` stream ``f``, checked; ``f`` is left at the data."""
    fmt = np.lib.format
    try:
        version = fmt.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = fmt.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, fortran, dtype = fmt.read_array_header_2_0(f)
        else:  # 3.0 only adds UTF-8 field names: structured arrays, which are not points
            raise FormatError(f"unsupported .npy format version {version[0]}.{version[1]} (expected 1.0 or 2.0)")
    except (FormatError, *_STREAM_ERRORS):
        raise
    except Exception as err:  # numpy's parser raises ValueError, SyntaxError, TokenError, ... on garbage
        raise FormatError(f"not a valid .npy array ({one_line(err)})") from None
    if any(d < 0 for d in shape):
        raise FormatError(f"not a valid .npy array (shape {shape} has a negative dimension)")
    return shape, fortran, dtype


_READ_CHUNK = 1 << 22


def _read_up_to(f: IO[bytes], n: int) -> bytes:
    """At most ``n`` bytes of ``f``, read in chunks so that memory follows the data that is there:
    an archive's directory may claim any size, and ``read(n)`` would allocate all ``n`` first."""
    if n <= _READ_CHUNK:
        return f.read(n)
    chunks, got = [], 0
    while got < n:
        chunk = f.read(min(n - got, _READ_CHUNK))
        if not chunk:
            break
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


def _read_npy_stream(f: IO[bytes], available: int, what: str) -> np.ndarray:
    """Read one array after checking the header's byte count against ``available``."""
    start = f.tell()
    shape, fortran, dtype = _npy_header(f)
    if dtype.hasobject:
        raise FormatError(f"{what} holds Python objects (pickle), which are not read")
    count = math.prod(shape)
    need = count * dtype.itemsize
    check_bytes(available - (f.tell() - start), need, f"a {shape} {dtype} array")
    data = _read_up_to(f, need)
    if len(data) != need:  # an archive member shorter than its directory entry says
        raise FormatError(f"truncated: {what} needs {need:,} bytes but only {len(data):,} follow its header")
    arr = np.frombuffer(data, dtype=dtype, count=count)
    return arr.reshape(shape, order="F" if fortran else "C")


def _check_real(arr: np.ndarray, what: str) -> np.ndarray:
    """``arr`` when it holds real numbers (integers or floats), else ``FormatError``."""
    real = np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)
    if arr.dtype.names is not None or not real:
        raise FormatError(f"{what} has dtype {arr.dtype}, expected numbers")
    return arr


def _points_from_array(arr: np.ndarray, what: str) -> tuple[np.ndarray, tuple[int, int] | None]:
    _check_real(arr, what)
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
        FormatError: Not a zip archive, a damaged member, no points array, a member as
            ``read_npy`` refuses it, or colour/intensity arrays of another length than the points.
    """
    try:
        zf = zipfile.ZipFile(path)
    except _ZIP_ERRORS as err:
        raise FormatError(f"not a valid .npz (zip) archive ({one_line(err)})") from None
    try:
        with zf:
            return _read_npz_members(zf)
    except EOFError:  # zipfile gives no message
        raise FormatError("corrupt .npz archive: a member's data ends before its recorded size") from None
    except _ZIP_ERRORS as err:
        raise FormatError(f"corrupt .npz archive: {one_line(err)}") from None


def _read_npz_members(zf: zipfile.ZipFile) -> Raw:
    infos = {i.filename[:-4]: i for i in zf.infolist() if i.filename.endswith(".npy")}
    if not infos:
        raise FormatError("the .npz archive holds no arrays")

    def load(key: str) -> np.ndarray:
        with zf.open(infos[key]) as f:
            return _read_npy_stream(f, infos[key].file_size, f"array {key!r}")

    key = "points" if "points" in infos else None
    if key is None:
        for k, info in infos.items():
            with zf.open(info) as f:
                shape, _, _ = _npy_header(f)
            is_xyz = (len(shape) == 2 and shape[1] == 3) or (len(shape) == 3 and shape[2] == 3)
            if is_xyz and k not in ("colors", "colours", "rgb"):
                key = k
                break
        if key is None:
            raise FormatError(f"no 'points' array and no (N, 3) / (H, W, 3) array among: {', '.join(infos)}")
    pts, organized = _points_from_array(load(key), f"array {key!r}")
    n = len(pts)
    colors = intensity = None
    ckey = next((k for k in ("colors", "colours", "rgb") if k in infos), None)
    if ckey is not None:
        c = _check_real(load(ckey), f"array {ckey!r}")
        if c.size != n * 3:
            raise FormatError(f"array {ckey!r} has shape {c.shape}, expected {n} colours")
        c = c.reshape(n, 3)
        colors = channels_to_uint8([c[:, 0], c[:, 1], c[:, 2]])
    if "intensity" in infos:
        i = _check_real(load("intensity"), "array 'intensity'")
        if i.size != n:
            raise FormatError(f"array 'intensity' has {i.size} values for {n} points")
        intensity = i.reshape(n).astype(np.float32)
    fmt = "npz (organized)" if organized else "npz"
    return Raw(pts, fmt, colors=colors, intensity=intensity, organized_shape=organized, meta={"npz_key": key})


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
        np.savez(f, **{k: np.asarray(v) for k, v in arrays.items()})  # type: ignore[arg-type]  # numpy's stub
    return Path(path)
