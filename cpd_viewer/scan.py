"""The in-memory scan every reader returns and every consumer takes (no file I/O here)."""

from __future__ import annotations

from dataclasses import InitVar, dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from cpd_viewer.types import Points, as_points


@dataclass(frozen=True)
class Scan:
    """A point cloud in millimetres, scan (camera) frame, finite points only.

    Organized scans (a camera's H x W pixel grid) keep the grid: ``organized_shape = (H, W)`` and
    ``pixel_index[i]`` is the row-major pixel (``row * W + col``) of ``points[i]``; invalid
    (NaN) pixels are absent from ``points``.
    """

    points: Points
    """(N, 3) float64, mm, scan frame."""

    path: Path | None = None
    """The file it was read from, if any."""

    format: str = "array"
    """E.g. 'ply (binary_little_endian)', 'pcd (binary_compressed)', 'npy (organized)'."""

    organized_shape: tuple[int, int] | None = None
    """(H, W) of the pixel grid for organized scans, else None."""

    pixel_index: npt.NDArray[np.int64] | None = None
    """(N,) row-major pixel of each point for organized scans, else None."""

    colors: npt.NDArray[np.uint8] | None = None
    """(N, 3) uint8 RGB when the file had colour."""

    intensity: npt.NDArray[np.float32] | None = None
    """(N,) intensity when the file had it."""

    n_input: int = 0
    """Points (or pixels) in the file, before NaN/inf were dropped."""

    n_nonfinite: int = 0
    """Points dropped because a coordinate was NaN or inf."""

    units_in_file: str = "mm"
    """'mm' or 'm' (or another unit name) as decided for the file."""

    units_reason: str = "given"
    """Why: 'given (--units mm)' or 'auto: extent 1.2 < 10, metres'."""

    scale_to_mm: float = 1.0
    """Factor applied to the file's coordinates to get millimetres."""

    meta: dict = field(default_factory=dict)
    """Anything else worth keeping (header fields, LAS scales...)."""

    finite_checked: InitVar[bool] = False
    """Not stored: True when the caller has already checked that ``points`` is a finite (N, 3)
    float64 array (``load_scan`` counts the finite points in its one pass over them), so the
    check here (another pass over the whole cloud) is skipped."""

    def __post_init__(self, finite_checked: bool) -> None:
        p = self.points
        if not (
            finite_checked and isinstance(p, np.ndarray) and p.dtype == np.float64 and p.ndim == 2 and p.shape[1] == 3
        ):
            as_points(self.points, "scan points")
        n = len(self.points)
        if self.pixel_index is not None and len(self.pixel_index) != n:
            raise ValueError(f"pixel_index has {len(self.pixel_index)} entries for {n} points")
        if self.colors is not None and len(self.colors) != n:
            raise ValueError(f"colors has {len(self.colors)} entries for {n} points")
        if self.intensity is not None and len(self.intensity) != n:
            raise ValueError(f"intensity has {len(self.intensity)} entries for {n} points")

    @property
    def n_points(self) -> int:
        return len(self.points)

    @property
    def is_organized(self) -> bool:
        return self.organized_shape is not None

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(min, max) corners in mm; zeros for an empty scan."""
        if len(self.points) == 0:
            return np.zeros(3), np.zeros(3)
        return self.points.min(axis=0), self.points.max(axis=0)

    @staticmethod
    def from_organized(grid: npt.ArrayLike, **kw) -> Scan:
        """Build from an (H, W, 3) mm grid with NaN for invalid pixels."""
        g = np.asarray(grid, dtype=np.float64)
        if g.ndim != 3 or g.shape[2] != 3:
            raise ValueError(f"organized grid must have shape (H, W, 3), got {g.shape}")
        h, w, _ = g.shape
        flat = g.reshape(-1, 3)
        valid = np.isfinite(flat).all(axis=1)
        idx = np.flatnonzero(valid).astype(np.int64)
        kw.setdefault("n_input", h * w)
        kw.setdefault("n_nonfinite", int(h * w - len(idx)))
        return Scan(points=flat[idx], organized_shape=(h, w), pixel_index=idx, **kw)

    def to_organized(self) -> np.ndarray:
        """(H, W, 3) grid with NaN where no point is; only for organized scans."""
        if self.organized_shape is None or self.pixel_index is None:
            raise ValueError("scan is not organized")
        h, w = self.organized_shape
        grid = np.full((h * w, 3), np.nan)
        grid[self.pixel_index] = self.points
        return grid.reshape(h, w, 3)
