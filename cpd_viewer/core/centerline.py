"""Stage 5, centerline: each rod surface point moved one rod radius inward along its normal.

With outward normals n_i on a round bar of radius r, ``c_i = p_i - r n_i`` lies on the bar's
axis. Beyond the paper, ``refine_iterations`` re-estimate each normal as the direction from
the mean of its neighbours' centerline points to the point, which removes the bias PCA has
where a neighbourhood is one-sided (the rod's visible edges). Points whose normal was poor land
off the axis, scattered: a voxel-occupancy count (``outlier_voxel_mm``) drops the ones in sparsely
filled voxels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cpd_viewer.config import CenterlineConfig
from cpd_viewer.core import kernels
from cpd_viewer.core.diagnostics import Diagnostics, DiagnosticsBuilder
from cpd_viewer.core.geometry import voxel_occupancy
from cpd_viewer.types import Points


@dataclass(frozen=True)
class CenterlineResult:
    points: Points
    """(C, 3) centerline points kept, scan frame, mm."""
    source_index: npt.NDArray[np.int64]
    """(C,) index of the rod point each centerline point came from."""
    normals: Points
    """(C, 3) the (refined) outward normals of the kept points."""
    rod_radius_mm: float
    n_outliers: int
    diagnostics: Diagnostics


def refine_reference(
    rod_points: Points, normals: Points, neighbors: npt.NDArray[np.int32], r: float, iterations: int
) -> tuple[Points, Points]:
    """numpy reference of ``kernels.refine_centerline``: (shifted points, refined normals)."""
    shifted = rod_points - r * normals
    n_ref = normals
    for _ in range(iterations):
        axis_pt = shifted[neighbors].mean(axis=1)
        v = rod_points - axis_pt
        ln = np.linalg.norm(v, axis=1)
        good = ln > 1e-9
        n_ref = np.where(good[:, None], v / np.where(good, ln, 1.0)[:, None], n_ref)
        shifted = rod_points - r * n_ref
    return shifted, n_ref


def extract_centerline(
    rod_points: Points,
    normals: Points,
    rod_radius_mm: float,
    cfg: CenterlineConfig,
    *,
    neighbors: npt.NDArray[np.int32] | None = None,
    k: int | None = None,
) -> CenterlineResult:
    """Shift rod points inward by ``rod_radius_mm`` and drop isolated results.

    Args:
        rod_points: (N, 3) rod surface points, scan frame, mm.
        normals: (N, 3) outward unit normals.
        rod_radius_mm: the bar's radius (cfg.rod_radius_mm overrides it when set).
        neighbors: (N, K) neighbour indices sorted by distance (the normals stage's), needed
            for refinement; the first ``k`` columns are used (all when k is None).
    """
    diag = DiagnosticsBuilder("centerline")
    r = cfg.rod_radius_mm if cfg.rod_radius_mm is not None else rod_radius_mm
    shifted = rod_points - r * normals
    if len(shifted) == 0:
        diag.fail("no rod points")
        return CenterlineResult(shifted, np.zeros(0, np.int64), normals, r, 0, diag.build())
    n_ref = normals
    kk = 0 if neighbors is None else (neighbors.shape[1] if k is None else min(int(k), neighbors.shape[1]))
    if cfg.refine_iterations and neighbors is not None and kk >= 2:
        shifted, n_ref = kernels.refine_centerline(
            np.ascontiguousarray(rod_points, dtype=np.float64),
            np.ascontiguousarray(normals, dtype=np.float64),
            np.ascontiguousarray(neighbors),
            kk,
            float(r),
            int(cfg.refine_iterations),
        )
        cosang = np.einsum("ij,ij->i", n_ref, normals)
        diag.metric(refine_median_change_deg=float(np.degrees(np.arccos(np.clip(np.median(cosang), -1, 1)))))
    occ = voxel_occupancy(shifted, cfg.outlier_voxel_mm)
    keep = np.flatnonzero(occ >= cfg.min_voxel_count)
    n_out = len(shifted) - len(keep)
    frac = n_out / len(shifted)
    diag.metric(rod_radius_mm=r, n_points=len(keep), n_outliers=n_out, outlier_fraction=frac)
    if len(keep) < 50:
        diag.fail(f"only {len(keep)} centerline points survive the outlier filter")
    elif frac > 0.25:
        diag.warn(f"{frac:.0%} of centerline points were isolated (poor normals or a wrong rod radius?)")
    return CenterlineResult(shifted[keep], keep.astype(np.int64), n_ref[keep], r, n_out, diag.build())
