"""Stage 1, preprocess: region of interest around the nominal fastener pose, flying pixels.

The ROI (a template-frame box, grown by a margin, placed at the nominal pose) is cut first so
every later step only touches the fastener. On organized scans, flying pixels (mixed depth at
silhouette edges, isolated outliers) are removed on the pixel grid: a pixel needs at least
``flying_pixel_min_neighbors`` of its 8 neighbours within ``flying_pixel_threshold_mm`` in depth.
Unorganized scans have no grid: their outliers are handled on the rod points (crop stage) and
on the centerline (voxel occupancy).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import numpy.typing as npt

from cpd_viewer.config import PreprocessConfig
from cpd_viewer.core import kernels
from cpd_viewer.core.diagnostics import Diagnostics, DiagnosticsBuilder
from cpd_viewer.core.geometry import to_frame
from cpd_viewer.types import Points, Transform


@dataclass(frozen=True)
class PreprocessResult:
    source: Points = field(repr=False)
    """(N, 3) the input scan points (the caller's array, not a copy), scan frame, mm."""
    index: npt.NDArray[np.int64]
    """(M,) index of each kept point in ``source``."""
    roi_min: npt.NDArray[np.float64]
    """ROI box corner (template frame at the nominal pose, margin included), mm."""
    roi_max: npt.NDArray[np.float64]
    T_scan_roi: Transform
    """Pose the ROI box was placed at (the nominal ``T_scan_template``)."""
    n_input: int
    n_roi: int
    n_flying: int
    diagnostics: Diagnostics
    pixel_index: npt.NDArray[np.int64] | None = field(default=None, repr=False)
    """Organized scans: the scan's (N,) row-major pixel of each ``source`` point (else None)."""
    width: int = 0
    """Organized scans: the image width (pixels)."""
    sample: Points | None = field(default=None, repr=False)
    """``thinned(sample_points)``, gathered in the filter's pass (``preprocess(sample_points=)``)."""
    sample_points: int = 0

    @cached_property
    def points(self) -> Points:
        """(M, 3) kept points, scan frame, mm (gathered on first use: later stages read
        ``source[index]`` directly)."""
        return kernels.take_rows(self.source, self.index)

    def thinned(self, max_points: int) -> Points:
        """About ``max_points`` of the kept points, deterministic. Organized scans: every row and
        column that is a multiple of s (a lattice of full-resolution lines, so straight edges
        keep their full-resolution position); else a stride over the points."""
        n = len(self.index)
        if n <= max_points:
            return self.points
        if self.sample is not None and self.sample_points == max_points:
            return self.sample
        if self.pixel_index is not None and self.width > 0:
            return kernels.lattice_points(
                self.source, self.index, self.pixel_index, self.width, kernels.lattice_step_for(self.n_roi, max_points)
            )
        sel = np.ascontiguousarray(self.index[:: -(-n // max(1, max_points))])
        return kernels.take_rows(self.source, sel)


_SCRATCH = threading.local()


def _scratch(name: str, size: int, dtype: type) -> np.ndarray:
    """A per-thread reusable buffer of at least ``size`` elements (contents undefined)."""
    bufs = getattr(_SCRATCH, "bufs", None)
    if bufs is None:
        bufs = _SCRATCH.bufs = {}
    buf = bufs.get(name)
    if buf is None or len(buf) < size or buf.dtype != dtype:
        buf = bufs[name] = np.empty(max(size, 1), dtype=dtype)
    return buf


def flying_pixel_mask(depth: npt.NDArray[np.float64], threshold_mm: float, min_neighbors: int) -> npt.NDArray[np.bool_]:
    """(H, W) True where a valid pixel has >= ``min_neighbors`` 8-neighbours within ``threshold_mm``.

    Depths and their differences are float32 (as in ``kernels.roi_flying_pixels``: the image is
    half the memory traffic; 3e-5 mm resolution at 600 mm).

    Args:
        depth: (H, W) depth (mm) with NaN for invalid pixels.
    """
    depth = np.asarray(depth, dtype=np.float32)
    threshold = np.float32(threshold_mm)
    h, w = depth.shape
    pad = np.full((h + 2, w + 2), np.nan, dtype=np.float32)
    pad[1:-1, 1:-1] = depth
    count = np.zeros((h, w), dtype=np.int8)
    with np.errstate(invalid="ignore"):
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                if dr == 0 and dc == 0:
                    continue
                nb = pad[1 + dr : 1 + dr + h, 1 + dc : 1 + dc + w]
                count += np.abs(nb - depth) < threshold
    return np.isfinite(depth) & (count >= min_neighbors)


def preprocess_reference(
    points: Points,
    lo: npt.NDArray[np.float64],
    hi: npt.NDArray[np.float64],
    T: Transform,
    cfg: PreprocessConfig,
    organized_shape: tuple[int, int] | None,
    pixel_index: npt.NDArray[np.int64] | None,
) -> npt.NDArray[np.int64]:
    """numpy reference of the kernels ``preprocess`` uses: indices kept (box already grown)."""
    p_t = to_frame(T, points)
    idx = np.flatnonzero(np.all((p_t >= lo) & (p_t <= hi), axis=1))
    if organized_shape is not None and pixel_index is not None and len(idx):
        w = organized_shape[1]
        pix = pixel_index[idx]
        rows, cols = pix // w, pix % w
        r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
        depth = np.full((r1 - r0, c1 - c0), np.nan)
        depth[rows - r0, cols - c0] = points[idx, 2]
        good = flying_pixel_mask(depth, cfg.flying_pixel_threshold_mm, cfg.flying_pixel_min_neighbors)
        idx = idx[good[rows - r0, cols - c0]]
    return idx


def preprocess(
    points: Points,
    roi_min: npt.ArrayLike,
    roi_max: npt.ArrayLike,
    T_scan_template_nominal: Transform,
    cfg: PreprocessConfig,
    *,
    organized_shape: tuple[int, int] | None = None,
    pixel_index: npt.NDArray[np.int64] | None = None,
    sample_points: int = 0,
) -> PreprocessResult:
    """Cut the ROI and remove flying pixels.

    Args:
        points: (N, 3) scan-frame points, mm, finite.
        roi_min, roi_max: template-frame ROI box (mm) before the margin.
        T_scan_template_nominal: where the fastener is expected.
        organized_shape, pixel_index: the pixel grid of an organized scan (see ``Scan``).
        sample_points: also gather ``thinned(sample_points)`` in the filter's pass (registration's).
    """
    diag = DiagnosticsBuilder("preprocess")
    lo = np.asarray(roi_min, float) - cfg.roi_margin_mm
    hi = np.asarray(roi_max, float) + cfg.roi_margin_mm
    n_input = len(points)

    # 1. ROI: a cheap scan-frame bounding box of the rotated ROI first, then the exact test.
    T = np.asarray(T_scan_template_nominal, dtype=np.float64)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    c_scan = corners @ T[:3, :3].T + T[:3, 3]
    smin, smax = c_scan.min(axis=0), c_scan.max(axis=0)
    R = T[:3, :3]
    exact = not np.allclose(np.abs(R), np.round(np.abs(R)), atol=1e-9)  # not axis-aligned
    pts = np.ascontiguousarray(points, dtype=np.float64)
    Rc, tc = np.ascontiguousarray(R), np.ascontiguousarray(T[:3, 3])

    # 2. Flying pixels on the grid (organized scans only), in the same two passes.
    n_flying = 0
    if organized_shape is not None and pixel_index is not None:
        h, w = int(organized_shape[0]), int(organized_shape[1])
        idx, n_roi, sample = kernels.roi_flying_pixels(
            pts,
            np.ascontiguousarray(pixel_index, dtype=np.int64),
            h,
            w,
            Rc,
            tc,
            lo,
            hi,
            smin,
            smax,
            exact,
            float(cfg.flying_pixel_threshold_mm),
            int(cfg.flying_pixel_min_neighbors),
            int(sample_points),
            _scratch("depth", (h + 2) * (w + 2), np.float32),
            _scratch("roi", len(pts), np.int32),
            _scratch("q", len(pts), np.int32),
        )
        n_roi = int(n_roi)
        n_flying = n_roi - len(idx)
        if len(idx) <= sample_points:
            sample = None  # thinned() returns all points
    else:
        sample = None
        idx = kernels.roi_indices(pts, Rc, tc, lo, hi, smin, smax, exact)
        n_roi = len(idx)
        diag.metric(note="unorganized scan: no pixel-grid outlier filter")

    diag.metric(n_input=n_input, n_roi=n_roi, n_flying=n_flying, n_kept=len(idx))
    if n_input == 0:
        diag.fail("the scan has no points")
    elif n_roi == 0:
        diag.fail("no points inside the region of interest: is the fastener in view, and are the units right?")
    elif n_roi < 0.05 * n_input and n_input > 1000:
        diag.warn(f"only {n_roi / n_input:.1%} of the scan lies in the region of interest")
    if n_roi and n_flying > 0.1 * n_roi:
        diag.warn(f"{n_flying / n_roi:.1%} of ROI points removed as flying pixels")
    return PreprocessResult(
        source=pts,
        index=idx,
        roi_min=lo,
        roi_max=hi,
        T_scan_roi=T_scan_template_nominal,
        n_input=n_input,
        n_roi=n_roi,
        n_flying=n_flying,
        diagnostics=diag.build(),
        pixel_index=None if organized_shape is None or pixel_index is None else np.asarray(pixel_index),
        width=0 if organized_shape is None else int(organized_shape[1]),
        sample=None if organized_shape is None or pixel_index is None else sample,
        sample_points=int(sample_points),
    )
