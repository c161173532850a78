"""Stage 3, crops: remove bolt, base plate, insulation block (and rail foot), keep the rod.

The removal regions live in the template frame (``core.regions``: the paper's axis-aligned
boxes, and cylinders, oriented boxes, half-spaces and "near a part" regions that fit the parts);
after registration they sit on the scan. Points inside the ROI and outside every removal region
are the elastic rod. The rod points are then voxel-downsampled (centroid per voxel) so the
normals see an even sampling. The same pass collects the points of the bolt's upper surface for
the plane stage.

Boxes go through one numba pass over the scan (``kernels.crop_pass``); the other regions are
tested afterwards on what the boxes left (template-frame coordinates of those points only).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from cpd_viewer.config import CropConfig
from cpd_viewer.core import kernels
from cpd_viewer.core.diagnostics import Diagnostics, DiagnosticsBuilder
from cpd_viewer.core.geometry import to_frame
from cpd_viewer.core.regions import Box, Region
from cpd_viewer.types import Points, Transform

CropBox = Box
"""A named template-frame AABB (the region type the crop stage has always had)."""


@dataclass(frozen=True)
class CropResult:
    rod_points: Points
    """(R, 3) rod points after voxel downsampling, scan frame, mm."""
    rod_points_full: int
    """Rod points before downsampling."""
    bolt_top_points: Points
    """(B, 3) points inside the bolt-top box, scan frame (for the plane stage)."""
    removed: dict[str, int]
    """Points each region removed, by region name (a point inside several counts for the first
    tested: boxes largest first, then the other regions largest first)."""
    n_roi: int
    """Points inside the registered ROI box."""
    n_isolated: int
    """Rod voxels dropped as isolated (fewer than 2 points in a 1.5 mm voxel)."""
    boxes: tuple[Region, ...]
    """The removal regions used (template frame, margin applied); each has ``min``/``max`` (its
    bounding box) and ``edges()`` (its wireframe)."""
    roi: Box
    T_scan_template: Transform
    diagnostics: Diagnostics
    rod_index: npt.NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    """(R_full,) index (into the input ``points``) of each full-resolution rod point kept, before
    the voxel downsampling: the scan points the rod points were averaged from."""
    collect: Box | None = None
    """The ``collect`` box of the call (template frame), or None."""
    collected_index: npt.NDArray[np.int64] | None = None
    """Index (into the input ``points``, ascending) of the points inside ``collect``, found in the
    same pass (the descriptors' insulation-block top: no second pass over the cloud)."""


_GRID_CELL_MM = 2.0
_GRID_CACHE: dict[bytes, tuple] = {}


def _box_grid(box_lo: np.ndarray, box_hi: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple:
    """``kernels.box_lists`` for these boxes, as ``crop_pass``'s grid arguments (cached: the
    boxes rarely change)."""
    key = np.concatenate([box_lo.ravel(), box_hi.ravel(), lo, hi]).tobytes()
    hit = _GRID_CACHE.get(key)
    if hit is None:
        if len(_GRID_CACHE) > 16:
            _GRID_CACHE.clear()
        x0, y0, nx, ny, start, boxes = kernels.box_lists(box_lo, box_hi, lo, hi, _GRID_CELL_MM)
        hit = _GRID_CACHE[key] = (x0, y0, _GRID_CELL_MM, nx, ny, start, boxes)
    return hit


def classify_reference(
    points: Points,
    T_scan_template: Transform,
    roi: Box,
    boxes: tuple[Region, ...] | list[Region],
    bolt_top: Region,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], dict[str, int], int]:
    """numpy reference of the crop's classification: (rod indices, bolt-top indices, removed per
    region name, points in the ROI); boxes are tested largest first, then the other regions."""
    p_t = to_frame(T_scan_template, points)
    idx = np.flatnonzero(roi.contains(p_t))
    n_roi = len(idx)
    removed = {b.name: 0 for b in boxes}
    for b in _test_order(boxes):
        inside = b.contains(p_t[idx])
        removed[b.name] += int(inside.sum())
        idx = idx[~inside]
    top = np.flatnonzero(bolt_top.contains(p_t))
    return idx, top, removed, n_roi


def _test_order(regions: tuple[Region, ...] | list[Region]) -> list[Region]:
    """Boxes first (the kernel's), each group largest first."""
    boxes = [r for r in regions if isinstance(r, Box)]
    other = [r for r in regions if not isinstance(r, Box)]
    key = lambda r: -r.volume_mm3()  # noqa: E731
    return sorted(boxes, key=key) + sorted(other, key=key)


def crop(
    points: Points,
    T_scan_template: Transform,
    roi: Box,
    boxes: tuple[Region, ...] | list[Region],
    bolt_top: Region,
    cfg: CropConfig,
    *,
    index: npt.NDArray[np.int64] | None = None,
    collect: Box | None = None,
) -> CropResult:
    """Split the preprocessed cloud into rod points and bolt-top points.

    Args:
        points: (N, 3) preprocessed scan points (scan frame, mm); with ``index``, the points
            ``points[index]`` are used (the preprocess stage's ``source`` and ``index``: no copy).
        T_scan_template: the registered pose.
        roi: keep-box (template frame); boxes: removal regions (template frame); bolt_top: the
            region whose points the bolt-top plane is fitted to.
        collect: a template-frame box whose points' indices the result also lists
            (``collected_index``: those ``kernels.to_frame_in_box_at`` keeps for the same box).
    """
    diag = DiagnosticsBuilder("crop")
    m = cfg.box_margin_mm
    used = tuple(b.grown(m) if m else b for b in boxes)
    # Largest boxes first: most removed points then leave after one test.
    box_list = [b for b in used if isinstance(b, Box)]
    others = [b for b in _test_order(used) if not isinstance(b, Box)]
    order = sorted(range(len(box_list)), key=lambda i: -box_list[i].volume_mm3())
    box_lo = np.array([box_list[i].min for i in order], dtype=np.float64).reshape(-1, 3)
    box_hi = np.array([box_list[i].max for i in order], dtype=np.float64).reshape(-1, 3)
    T = np.asarray(T_scan_template, dtype=np.float64)
    pts = np.ascontiguousarray(points, dtype=np.float64)
    sel = np.arange(len(pts), dtype=np.int64) if index is None else np.ascontiguousarray(index, dtype=np.int64)
    roi_lo, roi_hi = np.asarray(roi.min, float), np.asarray(roi.max, float)
    grid = _box_grid(box_lo, box_hi, roi_lo, roi_hi)
    top_lo, top_hi = np.asarray(bolt_top.min, float), np.asarray(bolt_top.max, float)
    # no collect box: an empty one (lo > hi) that no point is in
    col_lo = np.asarray(collect.min, float) if collect is not None else np.full(3, np.inf)
    col_hi = np.asarray(collect.max, float) if collect is not None else np.full(3, -np.inf)
    rod_idx, top_idx, col_idx, removed_sorted, n_roi = kernels.crop_pass(
        pts,
        sel,
        np.ascontiguousarray(T[:3, :3]),
        np.ascontiguousarray(T[:3, 3]),
        roi_lo,
        roi_hi,
        box_lo,
        box_hi,
        top_lo,
        top_hi,
        col_lo,
        col_hi,
        *grid,
    )
    removed: dict[str, int] = {b.name: 0 for b in used}
    for j, i in enumerate(order):
        removed[box_list[i].name] += int(removed_sorted[j])
    if others and len(rod_idx):
        p_t = to_frame(T, pts[rod_idx])
        keep = np.ones(len(rod_idx), bool)
        for r in others:
            rest = np.flatnonzero(keep)
            inside = r.contains(p_t[rest])
            removed[r.name] += int(inside.sum())
            keep[rest[inside]] = False
        rod_idx = rod_idx[keep]
    if not isinstance(bolt_top, Box) and len(top_idx):
        top_idx = top_idx[bolt_top.contains(to_frame(T, pts[top_idx]))]
    n_roi = int(n_roi)
    bolt_top_points = kernels.take_rows(pts, top_idx)

    # Isolated points (unorganized scans keep their flying pixels until here): fewer than 2
    # points in a 1.5 mm voxel; then the voxel centroids. One kernel, no copies of the points.
    n_candidates = len(rod_idx)
    rod, rod_idx = kernels.rod_voxels(pts, rod_idx, 1.5, 2, float(cfg.voxel_size_mm))
    n_isolated = n_candidates - len(rod_idx)
    n_full = len(rod_idx)

    diag.metric(
        n_roi=n_roi,
        rod_points_full=n_full,
        rod_points=len(rod),
        bolt_top_points=len(bolt_top_points),
        removed=dict(removed),
        n_isolated=n_isolated,
    )
    if len(rod) < cfg.min_rod_points:
        diag.fail(
            f"only {len(rod)} rod points left after the crops (need {cfg.min_rod_points}): "
            "registration off, clip missing, or boxes too large"
        )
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
        collect=collect,
        collected_index=col_idx if collect is not None else None,
    )
