"""``load_scan``: the one entry for reading a scan file, whatever its format.

A reader per suffix (one module per format) returns the file's coordinates in file units; here
they are checked, the NaN/inf points dropped and counted, the unit decided and the points scaled to
millimetres. Every problem with the file becomes one ``ScanLoadError`` line naming it.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from cpd_viewer.errors import ScanLoadError, one_line
from cpd_viewer.io._common import FormatError, Raw
from cpd_viewer.io.las import read_las
from cpd_viewer.io.npy import read_npy, read_npz
from cpd_viewer.io.pcd import read_pcd
from cpd_viewer.io.ply import read_ply
from cpd_viewer.io.text import read_text
from cpd_viewer.io.units import UNITS, decide_units
from cpd_viewer.scan import Scan

__all__ = ["SCAN_SUFFIXES", "load_scan"]

_READERS: dict[str, Callable[[Path], Raw]] = {
    ".ply": read_ply,
    ".pcd": read_pcd,
    ".xyz": read_text,
    ".txt": read_text,
    ".csv": read_text,
    ".npy": read_npy,
    ".npz": read_npz,
    ".las": read_las,
    ".laz": read_las,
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
    except FormatError as err:
        raise ScanLoadError(f"{p}: {one_line(err)}") from None
    except MemoryError:
        raise ScanLoadError(f"{p}: not enough memory to read it") from None
    except OSError as err:
        raise ScanLoadError(f"{p}: {err.strerror or err}") from None
    except Exception as err:  # a malformed file must never surface as a traceback
        kind, msg = type(err).__name__, one_line(err)
        detail = f"{kind}: {msg}" if msg != kind else kind
        raise ScanLoadError(f"{p}: cannot read it ({detail})") from err
    return _finish(p, raw, units)


def _finish(path: Path, raw: Raw, units: str) -> Scan:
    """Drop non-finite points, decide units, scale to mm and build the ``Scan``."""
    pts = raw.points
    n_input = len(pts)
    if n_input == 0:
        raise ScanLoadError(f"{path}: no points (empty cloud)")
    from cpd_viewer.io._kernels import float64_finite_bounds  # numba: imported on the first read

    # one pass: float64 (a float32 reader's view converted in it), finite rows, their bounding box
    pts, n_ok, lo, hi = float64_finite_bounds(pts)
    finite = None  # all finite; else per-column tests (~6x faster than isfinite(pts).all(axis=1) on (N, 3))
    if n_ok != n_input:
        finite = np.isfinite(pts[:, 0]) & np.isfinite(pts[:, 1]) & np.isfinite(pts[:, 2])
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
    unit, scale, reason = decide_units(pts, units, largest_side=float((hi - lo).max()))
    if scale != 1.0:  # in place when the reader's array is ours to change (np.frombuffer views are not)
        try:
            with np.errstate(over="raise"):  # the FP flag check after the multiply: no extra pass
                pts = np.multiply(pts, scale, out=pts) if pts.flags.writeable else pts * scale
        except FloatingPointError:
            raise ScanLoadError(
                f"{path}: coordinates too large for millimetres ({unit} x {scale:g} overflows float64)"
            ) from None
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
        finite_checked=True,  # the finite rows were counted (and the others dropped) above
    )
