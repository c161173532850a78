"""``save_scan``: write a :class:`~cpd_viewer.scan.Scan` in the format its file suffix names."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from cpd_viewer.io.npy import write_npy, write_npz
from cpd_viewer.io.pcd import write_pcd
from cpd_viewer.io.ply import write_ply
from cpd_viewer.scan import Scan

__all__ = ["save_scan"]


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
