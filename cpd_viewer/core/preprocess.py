"""Stage 1, preprocess: region of interest around the nominal fastener pose, flying pixels.

The ROI (a template-frame box, grown by a margin, placed at the nominal pose) is cut first so
every later step only touches the fastener. On organized scans, flying pixels (mixed depth at
silhouette edges, isolated outliers) are removed on the pixel grid: a pixel needs at least
``flying_pixel_min_neighbors`` of its 8 neighbours within ``flying_pixel_threshold_mm`` in depth.
Unorganized scans have no grid: their outliers are handled on the rod points (crop stage) and
on the centerline (voxel occupancy).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cpd_viewer.config import PreprocessConfig
from cpd_viewer.core.diagnostics import Diagnostics, DiagnosticsBuilder
from cpd_viewer.core.geometry import to_frame
from cpd_viewer.types import Points, Transform


@dataclass(frozen=True)
class PreprocessResult:
    points: Points
    """(M, 3) kept points, scan frame, mm."""
    index: npt.NDArray[np.int64]
    """(M,) index of each kept point in the input scan's points."""
    roi_min: npt.NDArray[np.float64]
    """ROI box corner (template frame at the nominal pose, margin included), mm."""
    roi_max: npt.NDArray[np.float64]
    T_scan_roi: Transform
    """Pose the ROI box was placed at (the nominal ``T_scan_template``)."""
    n_input: int
    n_roi: int
    n_flying: int
    diagnostics: Diagnostics


def flying_pixel_mask(
    depth: npt.NDArray[np.float64], threshold_mm: float, min_neighbors: int
) -> npt.NDArray[np.bool_]:
    """(H, W) True where a valid pixel has >= ``min_neighbors`` 8-neighbours within ``threshold_mm``.

    Args:
        depth: (H, W) depth (mm) with NaN for invalid pixels.
    """
    h, w = depth.shape
    pad = np.full((h + 2, w + 2), np.nan)
    pad[1:-1, 1:-1] = depth
    count = np.zeros((h, w), dtype=np.int8)
    with np.errstate(invalid="ignore"):
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                if dr == 0 and dc == 0:
                    continue
                nb = pad[1 + dr : 1 + dr + h, 1 + dc : 1 + dc + w]
                count += np.abs(nb - depth) < threshold_mm
    return np.isfinite(depth) & (count >= min_neighbors)


def preprocess(
    points: Points,
    roi_min: npt.ArrayLike,
    roi_max: npt.ArrayLike,
    T_scan_template_nominal: Transform,
    cfg: PreprocessConfig,
    *,
    organized_shape: tuple[int, int] | None = None,
    pixel_index: npt.NDArray[np.int64] | None = None,
) -> PreprocessResult:
    """Cut the ROI and remove flying pixels.

    Args:
        points: (N, 3) scan-frame points, mm, finite.
        roi_min, roi_max: template-frame ROI box (mm) before the margin.
        T_scan_template_nominal: where the fastener is expected.
        organized_shape, pixel_index: the pixel grid of an organized scan (see ``Scan``).
    """
    diag = DiagnosticsBuilder("preprocess")
    lo = np.asarray(roi_min, float) - cfg.roi_margin_mm
    hi = np.asarray(roi_max, float) + cfg.roi_margin_mm
    n_input = len(points)

    # 1. ROI: a cheap scan-frame bounding box of the rotated ROI first, then the exact test.
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    c_scan = corners @ T_scan_template_nominal[:3, :3].T + T_scan_template_nominal[:3, 3]
    smin, smax = c_scan.min(axis=0), c_scan.max(axis=0)
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    mask = (x >= smin[0]) & (x <= smax[0]) & (y >= smin[1]) & (y <= smax[1]) & (z >= smin[2]) & (z <= smax[2])
    idx = np.flatnonzero(mask)
    R = T_scan_template_nominal[:3, :3]
    if not np.allclose(np.abs(R), np.round(np.abs(R)), atol=1e-9):  # not axis-aligned: exact test
        p_t = to_frame(T_scan_template_nominal, points[idx])
        idx = idx[np.all((p_t >= lo) & (p_t <= hi), axis=1)]
    n_roi = len(idx)

    # 2. Flying pixels on the grid (organized scans only).
    n_flying = 0
    if organized_shape is not None and pixel_index is not None and n_roi:
        h, w = organized_shape
        pix = pixel_index[idx]
        rows, cols = pix // w, pix % w
        r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
        depth = np.full((r1 - r0, c1 - c0), np.nan)
        depth[rows - r0, cols - c0] = points[idx, 2]
        good = flying_pixel_mask(depth, cfg.flying_pixel_threshold_mm, cfg.flying_pixel_min_neighbors)
        keep = good[rows - r0, cols - c0]
        n_flying = int((~keep).sum())
        idx = idx[keep]
    elif organized_shape is None:
        diag.metric(note="unorganized scan: no pixel-grid outlier filter")

    kept = points[idx]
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
        points=kept,
        index=idx,
        roi_min=lo,
        roi_max=hi,
        T_scan_roi=T_scan_template_nominal,
        n_input=n_input,
        n_roi=n_roi,
        n_flying=n_flying,
        diagnostics=diag.build(),
    )
