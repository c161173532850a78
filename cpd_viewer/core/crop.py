"""Stage 3, AABB crops: remove bolt, base plate, insulation block (and rail foot), keep the rod.

Boxes are axis-aligned in the template frame; after registration they sit on the scan as
oriented boxes. Points inside the ROI and outside every removal box are the elastic rod. The
rod points are then voxel-downsampled (centroid per voxel) so the normals see an even sampling.
The same pass collects the points of the bolt's upper surface for the plane stage.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cpd_viewer.config import CropConfig
from cpd_viewer.core.diagnostics import Diagnostics, DiagnosticsBuilder
from cpd_viewer.core.geometry import to_frame, voxel_downsample, voxel_occupancy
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


def crop(
    points: Points,
    T_scan_template: Transform,
    roi: CropBox,
    boxes: tuple[CropBox, ...] | list[CropBox],
    bolt_top: CropBox,
    cfg: CropConfig,
) -> CropResult:
    """Split the preprocessed cloud into rod points and bolt-top points.

    Args:
        points: (N, 3) preprocessed scan points (scan frame, mm).
        T_scan_template: the registered pose.
        roi: keep-box (template frame); boxes: removal boxes (template frame); bolt_top: the box
            whose points the bolt-top plane is fitted to.
    """
    diag = DiagnosticsBuilder("crop")
    p_t = to_frame(T_scan_template, points)
    in_roi = np.all((p_t >= roi.min) & (p_t <= roi.max), axis=1)
    idx = np.flatnonzero(in_roi)
    n_roi = len(idx)
    m = cfg.box_margin_mm
    used = tuple(CropBox(b.name, b.min - m, b.max + m) for b in boxes)
    removed: dict[str, int] = {b.name: 0 for b in used}
    # Largest boxes first: each test then runs on fewer remaining points.
    for b in sorted(used, key=lambda b: -float(np.prod(b.max - b.min))):
        q = p_t[idx]
        inside = np.all((q >= b.min) & (q <= b.max), axis=1)
        removed[b.name] += int(inside.sum())
        idx = idx[~inside]
    rod_full = points[idx]
    top_mask = np.all((p_t >= bolt_top.min) & (p_t <= bolt_top.max), axis=1)
    bolt_top_points = points[top_mask]

    # Isolated points (unorganized scans keep their flying pixels until here).
    n_isolated = 0
    if len(rod_full):
        occ = voxel_occupancy(rod_full, 1.5)
        lonely = occ < 2
        n_isolated = int(lonely.sum())
        rod_full = rod_full[~lonely]
    rod, _ = voxel_downsample(rod_full, cfg.voxel_size_mm) if cfg.voxel_size_mm > 0 else (rod_full, None)

    diag.metric(n_roi=n_roi, rod_points_full=len(rod_full), rod_points=len(rod), bolt_top_points=len(bolt_top_points),
                removed=dict(removed), n_isolated=n_isolated)
    if len(rod) < cfg.min_rod_points:
        diag.fail(f"only {len(rod)} rod points left after the crops (need {cfg.min_rod_points}): "
                  "registration off, clip missing, or boxes too large")
    elif n_roi and len(rod_full) < 0.02 * n_roi:
        diag.warn(f"the rod is only {len(rod_full) / n_roi:.1%} of the ROI points")
    if len(bolt_top_points) < 30:
        diag.warn(f"only {len(bolt_top_points)} points on the bolt's upper surface")
    return CropResult(
        rod_points=rod,
        rod_points_full=len(rod_full),
        bolt_top_points=bolt_top_points,
        removed=removed,
        n_roi=n_roi,
        n_isolated=n_isolated,
        boxes=used,
        roi=roi,
        T_scan_template=T_scan_template,
        diagnostics=diag.build(),
    )
