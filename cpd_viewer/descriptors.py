"""Descriptors beyond the paper's sorted distances, computed from a finished ``PipelineResult``.

The paper's CPD vector sorts every centerline-to-bolt-top distance, which makes it independent
of point order but also throws away *where* along the clip a height changed. Tightening moves
the inner legs down with the bolt while the toes stay on the rail foot, so the information is
in the height profile along the clip and in the middle arch's gap to the insulation block (the
paper's own definition of 270 degrees is "the arch just touches the block"). Between fasteners
the clip's free height and shape vary; features that are referenced to fixed parts (the base
plate, the block top) and that compare regions of the same clip carry over between fasteners
better than absolute distances do.

Everything here is pure numpy on arrays the pipeline already produced (no I/O, no torch/viser).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from cpd_viewer.core.geometry import to_frame
from cpd_viewer.types import Points


@dataclass(frozen=True)
class RodRadiusEstimate:
    """The bar radius measured from the scan (the clip's bar has a +-0.1 mm tolerance)."""

    radius_mm: float
    """Median over local neighbourhoods of the normal-convergence radius (mm)."""
    spread_mm: float
    """Half the 25-75 % inter-quantile range of the local estimates (mm)."""
    n_neighborhoods: int


def estimate_rod_radius(
    rod_points: Points, normals: Points, *, neighborhood: int = 200, stride: int = 40
) -> RodRadiusEstimate:
    """Radius at which the surface normals of a neighbourhood converge onto one axis point.

    For points ``p_i`` on a tube with outward normals ``n_i``, ``p_i - r n_i`` is the same axis
    point for every i of a short piece; least squares over r gives
    ``r = sum (p_i - p_mean) . (n_i - n_mean) / sum |n_i - n_mean|^2``.

    Args:
        rod_points: (N, 3) rod surface points (mm). normals: (N, 3) outward unit normals.
        neighborhood: points per local piece (~3 mm of bar at 0.5 mm spacing).
        stride: one piece centred on every ``stride``-th point.
    """
    n = len(rod_points)
    if n < max(20, neighborhood // 4):
        return RodRadiusEstimate(float("nan"), float("nan"), 0)
    k = min(neighborhood, n)
    centres = rod_points[::stride]
    _, nb = cKDTree(rod_points).query(centres, k=k)
    P = rod_points[nb]
    N = normals[nb]
    dp = P - P.mean(axis=1, keepdims=True)
    dn = N - N.mean(axis=1, keepdims=True)
    den = (dn * dn).sum(axis=(1, 2))
    good = den > 1e-6 * k  # the normals must spread (a flat piece has no axis)
    lam = (dp * dn).sum(axis=(1, 2))[good] / den[good]
    lam = lam[np.isfinite(lam) & (lam > 0)]
    if len(lam) == 0:
        return RodRadiusEstimate(float("nan"), float("nan"), 0)
    q25, q50, q75 = np.percentile(lam, [25, 50, 75])
    return RodRadiusEstimate(float(q50), float((q75 - q25) / 2), int(len(lam)))


@dataclass(frozen=True)
class ArchGap:
    """The middle arch's underside above the insulation block (template frame, mm)."""

    gap_mm: float
    """Arch underside minus block top (nan when either is not measurable)."""
    arch_axis_z_mm: float
    """Median height of the arch's centerline points near the symmetry plane."""
    block_top_z_mm: float
    """Median height of the block-top points."""
    radius_mm: float
    n_arch_points: int
    n_block_points: int


def measure_arch_gap(
    centerline_t: Points,
    block_points_t: Points,
    radius_mm: float,
    *,
    slab_half_width_mm: float = 3.0,
    arch_y_range: tuple[float, float] = (15.0, 45.0),
) -> ArchGap:
    """Midpoint gap (the paper's 'centerline clearance' method).

    Args:
        centerline_t: (C, 3) centerline points in the template frame.
        block_points_t: (B, 3) scan points on the insulation block top, template frame.
        radius_mm: bar radius to subtract from the axis height.
        slab_half_width_mm: centerline points with |x| below this are the arch's middle.
        arch_y_range: y range (template frame) that holds the middle arch.
    """
    sel = (np.abs(centerline_t[:, 0]) < slab_half_width_mm) & (centerline_t[:, 1] > arch_y_range[0]) & (
        centerline_t[:, 1] < arch_y_range[1]
    )
    arch = centerline_t[sel]
    nan = float("nan")
    if len(arch) < 5 or len(block_points_t) < 20:
        return ArchGap(nan, nan, nan, radius_mm, int(len(arch)), int(len(block_points_t)))
    z_axis = float(np.median(arch[:, 2]))
    z_block = float(np.median(block_points_t[:, 2]))
    return ArchGap(z_axis - radius_mm - z_block, z_axis, z_block, radius_mm, int(len(arch)), int(len(block_points_t)))


def clip_profile(
    centerline_t: Points,
    nominal_polyline_t: Points,
    *,
    n_bins: int = 64,
    min_count: int = 5,
    max_offset_mm: float = 8.0,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int64]]:
    """Height (template z) of the centerline along the clip, in arc-length bins.

    Each centerline point is assigned to the nearest point of the template's nominal clip
    centerline; its arc length picks the bin. Bins with fewer than ``min_count`` points are NaN
    (occluded under the washer, or cropped).

    Returns:
        (n_bins,) mean height per bin (mm; NaN where empty) and (n_bins,) counts.
    """
    seg = np.linalg.norm(np.diff(nominal_polyline_t, axis=0), axis=1)
    s_nom = np.r_[0.0, np.cumsum(seg)]
    dist, idx = cKDTree(nominal_polyline_t).query(centerline_t)
    near = dist < max_offset_mm
    b = np.minimum((s_nom[idx[near]] / s_nom[-1] * n_bins).astype(np.int64), n_bins - 1)
    cnt = np.bincount(b, minlength=n_bins)
    zs = np.bincount(b, weights=centerline_t[near, 2], minlength=n_bins)
    prof = np.where(cnt >= min_count, zs / np.maximum(cnt, 1), np.nan)
    return prof, cnt


@dataclass(frozen=True)
class Descriptors:
    """Per-scan descriptors for the improved regressor (all mm, template frame)."""

    profile: npt.NDArray[np.float64]
    """(n_bins,) centerline height along the clip (NaN bins: not seen)."""
    profile_counts: npt.NDArray[np.int64]
    radius: RodRadiusEstimate
    gap: ArchGap
    bolt_top_z_mm: float
    """Height of the fitted bolt-top plane above the base plate at the bolt axis."""

    def vector(self) -> npt.NDArray[np.float64]:
        """Flat vector: profile bins, then gap, bolt-top height, radius (NaN where unmeasured)."""
        return np.r_[self.profile, self.gap.gap_mm, self.bolt_top_z_mm, self.radius.radius_mm]


def compute_descriptors(result, template, *, n_bins: int = 64) -> Descriptors:
    """Descriptors of a successful ``PipelineResult`` with its ``Template``.

    Needs the template's nominal clip centerline (part ``rod_centerline``) for the profile and
    its ``midpoint_gap.block_top_box`` for the gap.
    """
    if not result.ok:
        raise ValueError(f"no descriptors: {result.failed_stage} failed: {result.error}")
    T = result.registration.T_scan_template
    cl_t = to_frame(T, result.centerline.points)
    rad = estimate_rod_radius(result.crop.rod_points, result.normals.normals)  # PCA normals: independent of r
    r = rad.radius_mm if np.isfinite(rad.radius_mm) else template.rod_radius_mm
    # Block top from the preprocessed cloud (the crop removed the block from the rod points).
    mg = template.midpoint_gap or {}
    box = mg.get("block_top_box")
    if box is not None:
        lo, hi = np.asarray(box["min"], float), np.asarray(box["max"], float)
        pre_t = to_frame(T, result.preprocess.points)
        block = pre_t[np.all((pre_t >= lo) & (pre_t <= hi), axis=1)]
        y_range = (lo[1] - 5.0, hi[1] + 5.0)
    else:
        block = np.zeros((0, 3))
        y_range = (15.0, 45.0)
    gap = measure_arch_gap(cl_t, block, r, slab_half_width_mm=float(mg.get("slab_half_width_mm", 3.0)),
                           arch_y_range=y_range)
    nominal = template.parts.get("rod_centerline")
    if nominal is not None and len(nominal) > 1:
        prof, cnt = clip_profile(cl_t, nominal, n_bins=n_bins)
    else:
        prof, cnt = np.full(n_bins, np.nan), np.zeros(n_bins, np.int64)
    # Bolt-top plane height at the bolt axis, in the template frame.
    axis_scan = T[:3, 3]
    up = T[:3, 2]
    denom = float(result.plane.normal @ up)
    s = -(result.plane.normal @ axis_scan + result.plane.offset) / denom if abs(denom) > 1e-6 else float("nan")
    return Descriptors(prof, cnt, rad, gap, float(s))
