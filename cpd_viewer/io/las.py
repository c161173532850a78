"""LAS / LAZ (laspy; LAZ needs a backend such as lazrs). laspy is imported only when one is read.

Before laspy reads anything, ``_las_checks`` checks the header's offsets, (E)VLR counts and the
LASzip VLR; before it reads the points, the point count is checked against the bytes after the
point-data offset (for LAZ, against the largest expansion a compressed stream allows) and the
LAZ chunk table against the point count.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cpd_viewer.errors import one_line
from cpd_viewer.io._common import FormatError, Raw, channels_to_uint8, check_bytes
from cpd_viewer.io._las_checks import check_chunk_table, check_header

__all__ = ["read_las"]


def _is_backend_panic(err: BaseException) -> bool:
    """A Rust panic in the LAZ backend (pyo3's ``PanicException`` derives from ``BaseException``)."""
    return type(err).__name__ == "PanicException"


def read_las(path: Path) -> Raw:
    """Read a LAS or LAZ file's scaled x/y/z, colour (16-bit shifted to 8) and intensity.

    Raises:
        FormatError: laspy or a LAZ backend missing, a point count the file cannot hold, or
            anything laspy refuses (its message, on one line).
    """
    try:
        import laspy
    except ImportError:
        raise FormatError("reading LAS/LAZ needs laspy (pip install 'laspy[lazrs]')") from None
    size = path.stat().st_size
    chunk_size = check_header(path, size)
    backends = laspy.LazBackend.detect_available()
    try:
        with laspy.open(str(path), laz_backend=backends) as reader:
            hdr = reader.header
            n = int(hdr.point_count)
            rec = int(hdr.point_format.size)
            compressed = bool(hdr.are_points_compressed)
            if compressed and not backends:
                raise FormatError(
                    "LAZ (compressed) points but no LAZ backend is installed (pip install 'laspy[lazrs]')"
                )
            avail = size - int(hdr.offset_to_point_data)
            if not compressed:
                check_bytes(avail, n * rec, f"{n:,} points")
            else:
                if n * rec > 200 * max(avail, 0) + (1 << 20):
                    raise FormatError(f"truncated or corrupt LAZ: {n:,} points cannot come from {avail:,} bytes")
                check_chunk_table(path, size, int(hdr.offset_to_point_data), n, chunk_size)
            las = reader.read()
    except FormatError:
        raise
    except Exception as err:  # laspy raises many types (LaspyException, ValueError, struct.error, ...)
        raise FormatError(f"cannot read LAS/LAZ: {one_line(err)}") from None
    except BaseException as err:
        if not _is_backend_panic(err):
            raise  # KeyboardInterrupt, SystemExit
        raise FormatError(f"corrupt LAZ data: the LAZ backend gave up ({one_line(err)})") from None
    if len(las.points) != n:
        raise FormatError(f"truncated: the header promises {n:,} points but {len(las.points):,} were read")
    pts = np.column_stack([np.asarray(las.x, np.float64), np.asarray(las.y, np.float64), np.asarray(las.z, np.float64)])
    dims = set(las.point_format.dimension_names)
    colors = None
    if {"red", "green", "blue"} <= dims:
        colors = channels_to_uint8([np.asarray(las.red), np.asarray(las.green), np.asarray(las.blue)])
    intensity = np.asarray(las.intensity, dtype=np.float32) if "intensity" in dims else None
    version = f"{hdr.version.major}.{hdr.version.minor}"
    meta = {
        "las_version": version,
        "point_format": int(hdr.point_format.id),
        "scales": [float(s) for s in hdr.scales],
        "offsets": [float(o) for o in hdr.offsets],
    }
    kind = "laz" if compressed else "las"
    return Raw(
        pts, f"{kind} {version} (point format {hdr.point_format.id})", colors=colors, intensity=intensity, meta=meta
    )
