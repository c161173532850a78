"""Stage 3, AABB crops: remove bolt, base plate, insulation block (and rail foot), keep the rod.

Boxes are axis-aligned in the template frame; after registration they sit on the scan as
oriented boxes. Points inside the ROI and outside every removal box are the elastic rod. The
rod points are then voxel-downsampled (centroid per voxel) so the normals see an even sampling.
The same pass collects the points of the bolt's upper surface for the plane stage.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from cpd_viewer.config import CropConfig
from cpd_viewer.core import kernels
from cpd_viewer.core.diagnostics import Diagnostics, DiagnosticsBuilder
from cpd_viewer.core.geometry import to_frame
from cpd_viewer.types import Points, Transform


@dataclass(frozen=True)
class CropBox:
    """A named template-frame AABB."""

    name: str
    min: npt.NDArray[np.float64]
    max: npt.NDArray[np.float64]


@dataclass(frozen=True)
class CropResult:
    rod_points: Points
    """(R, 3) rod points after voxel downsampling, scan frame, mm."""
    rod_points_full: int
    """Rod points before downsampling."""
    bolt_top_points: Points
    """(B, 3) points inside the bolt-top box, scan frame (for the plane stage)."""
    removed: dict[str, int]
    """Points each box removed (a point inside several boxes counts for the first)."""
    n_roi: int
    """Points inside the registered ROI box."""
    n_isolated: int
    """Rod voxels dropped as isolated (fewer than 2 points in a 1.5 mm voxel)."""
    boxes: tuple[CropBox, ...]
    """The removal boxes used (template frame, margin applied)."""
    roi: CropBox
    T_scan_template: Transform
    diagnostics: Diagnostics
    rod_index: npt.NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    """(R_full,) index (into the input ``points``) of each full-resolution rod point kept, before
    the voxel downsampling: the scan points the rod points were averaged from."""


_GRID_CELL_MM = 2.0
_GRID_CACHE: dict[bytes, tuple] = {}


def _box_grid(box_lo: np.ndarray, box_hi: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple:
    """``kernels.box_lists`` for these boxes (cached: the boxes rarely change)."""
    key = np.concatenate([box_lo.ravel(), box_hi.ravel(), lo, hi]).tobytes()
    hit = _GRID_CACHE.get(key)
    if hit is None:
        if len(_GRID_CACHE) > 16:
            _GRID_CACHE.clear()
        hit = _GRID_CACHE[key] = kernels.box_lists(box_lo, box_hi, lo, hi, _GRID_CELL_MM)
    return hit


def classify_reference(
    points: Points, T_scan_template: Transform, roi: CropBox, boxes: tuple[CropBox, ...] | list[CropBox],
    bolt_top: CropBox,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], dict[str, int], int]:
    """numpy reference of ``kernels.crop_pass``: (rod indices, bolt-top indices, removed per box
    name, points in the ROI); boxes are tested largest first."""
    p_t = to_frame(T_scan_template, points)
    idx = np.flatnonzero(np.all((p_t >= roi.min) & (p_t <= roi.max), axis=1))
    n_roi = len(idx)
    removed = {b.name: 0 for b in boxes}
    for b in sorted(boxes, key=lambda b: -float(np.prod(b.max - b.min))):
        inside = np.all((p_t[idx] >= b.min) & (p_t[idx] <= b.max), axis=1)
        removed[b.name] += int(inside.sum())
        idx = idx[~inside]
    top = np.flatnonzero(np.all((p_t >= bolt_top.min) & (p_t <= bolt_top.max), axis=1))
    return idx, top, removed, n_roi


def crop(
    points: Points,
    T_scan_template: Transform,
    roi: CropBox,
    boxes: tuple[CropBox, ...] | list[CropBox],
    bolt_top: CropBox,
    cfg: CropConfig,
    *,
    index: npt.NDArray[np.int64] | None = None,
) -> CropResult:
    """Split the preprocessed cloud into rod points and bolt-top points.

    Args:
        points: (N, 3) preprocessed scan points (scan frame, mm); with ``index``, the points
            ``points[index]`` are used (the preprocess stage's ``source`` and ``index``: no copy).
        T_scan_template: the registered pose.
        roi: keep-box (template frame); boxes: removal boxes (template frame); bolt_top: the box
            whose points the bolt-top plane is fitted to.
    """
    diag = DiagnosticsBuilder("crop")
    m = cfg.box_margin_mm
    used = tuple(CropBox(b.name, b.min - m, b.max + m) for b in boxes)
    # Largest boxes first: most removed points then leave after one test.
    order = sorted(range(len(used)), key=lambda i: -float(np.prod(used[i].max - used[i].min)))
    box_lo = np.array([used[i].min for i in order], dtype=np.float64).reshape(-1, 3)
    box_hi = np.array([used[i].max for i in order], dtype=np.float64).reshape(-1, 3)
    T = np.asarray(T_scan_template, dtype=np.float64)
    pts = np.ascontiguousarray(points, dtype=np.float64)
    sel = np.arange(len(pts), dtype=np.int64) if index is None else np.ascontiguousarray(index, dtype=np.int64)
    roi_lo, roi_hi = np.asarray(roi.min, float), np.asarray(roi.max, float)
    grid = _box_grid(box_lo, box_hi, roi_lo, roi_hi)
    rod_idx, top_idx, removed_sorted, n_roi = kernels.crop_pass(
        pts, sel, np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]), roi_lo, roi_hi, box_lo, box_hi,
        np.asarray(bolt_top.min, float), np.asarray(bolt_top.max, float), grid[0], grid[1], _GRID_CELL_MM,
        *grid[2:])
    removed: dict[str, int] = {b.name: 0 for b in used}
    for j, i in enumerate(order):
        removed[used[i].name] += int(removed_sorted[j])
    n_roi = int(n_roi)
    bolt_top_points = kernels.take_rows(pts, top_idx)

    # Isolated points (unorganized scans keep their flying pixels until here): fewer than 2
    # points in a 1.5 mm voxel; then the voxel centroids. One kernel, no copies of the points.
    n_candidates = len(rod_idx)
    rod, rod_idx = kernels.rod_voxels(pts, rod_idx, 1.5, 2, float(cfg.voxel_size_mm))
    n_isolated = n_candidates - len(rod_idx)
    n_full = len(rod_idx)

    diag.metric(n_roi=n_roi, rod_points_full=n_full, rod_points=len(rod), bolt_top_points=len(bolt_top_points),
                removed=dict(removed), n_isolated=n_isolated)
    if len(rod) < cfg.min_rod_points:
        diag.fail(f"only {len(rod)} rod points left after the crops (need {cfg.min_rod_points}): "
                  "registration off, clip missing, or boxes too large")
    elif n_roi and n_full < 0.02 * n_roi:
        diag.warn(f"the rod is only {n_full / n_roi:.1%} of the ROI points")
    if len(bolt_top_points) < 30:
        diag.warn(f"only {len(bolt_top_points)} points on the bolt's upper surface")
    return CropResult(
        rod_points=rod,
        rod_points_full=n_full,
        bolt_top_points=bolt_top_points,
        removed=removed,
        n_roi=n_roi,
        n_isolated=n_isolated,
        boxes=used,
        roi=roi,
        T_scan_template=T_scan_template,
        diagnostics=diag.build(),
        rod_index=rod_idx,
    )
