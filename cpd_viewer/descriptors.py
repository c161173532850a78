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

import weakref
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
    """Median over short pieces of the bar of a least-squares circle fit (mm)."""
    spread_mm: float
    """Half the 25-75 % inter-quantile range of the piece estimates (mm)."""
    n_pieces: int


def estimate_rod_radius(
    rod_points: Points, normals: Points, *, neighborhood: int = 150, stride: int = 40
) -> RodRadiusEstimate:
    """Bar radius from circle fits to cross-sections of short pieces of the rod.

    For each piece (``neighborhood`` points around every ``stride``-th point): the local axis is
    the direction the surface normals spread least in (normals of a tube are perpendicular to its
    axis), the points are projected onto the plane across it, and a circle is fitted (algebraic
    fit, then Gauss-Newton on the geometric distance); the median over pieces is robust to the
    few that straddle a bend or an edge. A piece spans ~60 degrees of the section, enough at
    0.03 mm noise. Independent of the template's radius; within ~0.02 mm on synthetic scans.

    Args:
        rod_points: (N, 3) rod surface points (mm). normals: (N, 3) unit normals (any sign).
    """
    n = len(rod_points)
    nan = float("nan")
    if n < 50:
        return RodRadiusEstimate(nan, nan, 0)
    k = min(neighborhood, n)
    _, nb = cKDTree(rod_points).query(rod_points[::stride], k=k)
    Q = rod_points[nb]
    M = normals[nb]
    _, vec = np.linalg.eigh(np.einsum("nki,nkj->nij", M, M))
    axis = vec[:, :, 0]
    helper = np.where(np.abs(axis[:, [0]]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(axis, e1)
    X = Q - Q.mean(axis=1, keepdims=True)
    u = np.einsum("nki,ni->nk", X, e1)
    v = np.einsum("nki,ni->nk", X, e2)
    A = np.stack([u, v, np.ones_like(u)], axis=-1)
    b = -(u * u + v * v)
    AtA = np.einsum("nki,nkj->nij", A, A) + 1e-12 * np.eye(3)
    sol = np.linalg.solve(AtA, np.einsum("nki,nk->ni", A, b)[..., None])[..., 0]
    cx, cy = -sol[:, 0] / 2, -sol[:, 1] / 2
    r = np.sqrt(np.maximum(cx * cx + cy * cy - sol[:, 2], 0.0))
    for _ in range(5):
        du, dv = u - cx[:, None], v - cy[:, None]
        d = np.sqrt(du * du + dv * dv) + 1e-12
        J = np.stack([-du / d, -dv / d, -np.ones_like(d)], axis=-1)
        JtJ = np.einsum("nki,nkj->nij", J, J) + 1e-9 * np.eye(3)
        step = np.linalg.solve(JtJ, -np.einsum("nki,nk->ni", J, d - r[:, None])[..., None])[..., 0]
        cx, cy, r = cx + step[:, 0], cy + step[:, 1], r + step[:, 2]
    good = np.isfinite(r) & (r > 0)
    if not good.any():
        return RodRadiusEstimate(nan, nan, 0)
    q25, q50, q75 = np.percentile(r[good], [25, 50, 75])
    return RodRadiusEstimate(float(q50), float((q75 - q25) / 2), int(good.sum()))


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
    arch_xy_mm: tuple[float, float] = (float("nan"), float("nan"))
    """Where the gap is smallest: the median x, y of that bin's centerline points (template frame)."""


def measure_arch_gap(
    centerline_t: Points,
    block_points_t: Points,
    radius_mm: float,
    *,
    footprint_min: tuple[float, float] = (-45.0, 18.0),
    footprint_max: tuple[float, float] = (45.0, 40.0),
    bin_mm: float = 2.0,
    min_bin_points: int = 5,
) -> ArchGap:
    """Smallest gap between the clip's underside and the insulation block top (midpoint gap).

    The underside of the arch is hidden from the camera, so it is the centerline minus the bar
    radius. Centerline points over the block's footprint are binned along x; the gap is the
    smallest bin median of (z - radius) minus the block top (median of the block-top points).

    Args:
        centerline_t: (C, 3) centerline points in the template frame.
        block_points_t: (B, 3) scan points on the block's top, template frame.
        radius_mm: the bar radius (measured: the bar has a +-0.1 mm tolerance).
        footprint_min, footprint_max: the block's xy footprint (template frame).
    """
    lo, hi = np.asarray(footprint_min, float), np.asarray(footprint_max, float)
    sel = np.all((centerline_t[:, :2] >= lo) & (centerline_t[:, :2] <= hi), axis=1)
    arch = centerline_t[sel]
    nan = float("nan")
    if len(arch) < min_bin_points or len(block_points_t) < 20:
        return ArchGap(nan, nan, nan, radius_mm, int(len(arch)), int(len(block_points_t)))
    b = np.floor((arch[:, 0] - lo[0]) / bin_mm).astype(np.int64)
    order = np.argsort(b, kind="stable")
    b, z = b[order], arch[order, 2]
    starts = np.flatnonzero(np.r_[True, b[1:] != b[:-1]])
    ends = np.r_[starts[1:], len(b)]
    xy = arch[order, :2]
    bins = [(float(np.median(z[s:e])), s, e) for s, e in zip(starts, ends) if e - s >= min_bin_points]
    if not bins:
        return ArchGap(nan, nan, nan, radius_mm, int(len(arch)), int(len(block_points_t)))
    z_axis, s0, e0 = min(bins)
    at = np.median(xy[s0:e0], axis=0)
    z_block = float(np.median(block_points_t[:, 2]))
    return ArchGap(z_axis - radius_mm - z_block, z_axis, z_block, radius_mm, int(len(arch)), int(len(block_points_t)),
                   (float(at[0]), float(at[1])))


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
    cpd_quantiles: npt.NDArray[np.float64]
    """(64,) the CPD profile of the re-extracted (measured-radius) centerline, as quantiles."""

    def vector(self) -> npt.NDArray[np.float64]:
        """Flat vector: profile bins, then gap, bolt-top height, radius (NaN where unmeasured)."""
        return np.r_[self.profile, self.gap.gap_mm, self.bolt_top_z_mm, self.radius.radius_mm]


_LAST: tuple[weakref.ref, weakref.ref, int, Descriptors] | None = None
"""The last (result, template, n_bins) -> descriptors: the feature sets of one scan (gap-plus,
cpd-plus, profile in an evaluation; the app's arch-gap layer and its cache entry) share one
computation. Weak references: a dropped result is never kept alive or matched by a new one."""


def compute_descriptors(result, template, *, n_bins: int = 64) -> Descriptors:
    """Descriptors of a successful ``PipelineResult`` with its ``Template`` (the same objects as
    the previous call return the previous, identical answer without recomputing).

    The bar radius is measured (``estimate_rod_radius``) and the centerline re-extracted with it
    (the pipeline's centerline uses the template's nominal radius, as the paper does; a bar
    0.1 mm thinner than nominal puts that centerline 0.1 mm too deep, which is 12 degrees of bolt
    travel). Needs the template's nominal clip centerline (part ``rod_centerline``) for the
    profile and its ``midpoint_gap.block_top_box`` for the gap.
    """
    global _LAST
    last = _LAST
    if last is not None and last[0]() is result and last[1]() is template and last[2] == n_bins:
        return last[3]
    desc = _compute_descriptors(result, template, n_bins)
    _LAST = (weakref.ref(result), weakref.ref(template), n_bins, desc)
    return desc


def _compute_descriptors(result, template, n_bins: int) -> Descriptors:
    from dataclasses import replace

    from cpd_viewer.core.centerline import extract_centerline
    from cpd_viewer.core.features import resample_sorted

    if not result.ok:
        raise ValueError(f"no descriptors: {result.failed_stage} failed: {result.error}")
    T = result.registration.T_scan_template
    nres = result.normals
    rad = estimate_rod_radius(result.crop.rod_points, nres.normals)
    r = rad.radius_mm if np.isfinite(rad.radius_mm) else template.rod_radius_mm
    cfg_c = replace(result.config.centerline, rod_radius_mm=r)
    cl = extract_centerline(result.crop.rod_points, nres.normals, r, cfg_c, neighbors=nres.neighbors[:, : nres.k])
    cl_t = to_frame(T, cl.points)
    distances = np.abs(result.plane.signed_distance(cl.points))
    # Block top from the preprocessed cloud (the crop removed the block from the rod points).
    mg = template.midpoint_gap or {}
    box = mg.get("block_top_box")
    if box is not None:
        lo, hi = np.asarray(box["min"], float), np.asarray(box["max"], float)
        pre_t = to_frame(T, result.preprocess.points)
        block = pre_t[np.all((pre_t >= lo) & (pre_t <= hi), axis=1)]
        # The block's footprint: the top box grown back by its inset (it stays clear of the edges).
        foot_lo, foot_hi = (lo[0] - 2.0, lo[1] - 2.0), (hi[0] + 2.0, hi[1] + 2.0)
    else:
        block = np.zeros((0, 3))
        foot_lo, foot_hi = (-45.0, 18.0), (45.0, 40.0)
    gap = measure_arch_gap(cl_t, block, r, footprint_min=foot_lo, footprint_max=foot_hi)
    nominal = template.parts.get("rod_centerline")
    if nominal is not None and len(nominal) > 1:
        prof, cnt = clip_profile(cl_t, nominal, n_bins=n_bins)
    else:
        prof, cnt = np.full(n_bins, np.nan), np.zeros(n_bins, np.int64)
    # Bolt-top plane height at the bolt axis, in the template frame.
    up = T[:3, 2]
    denom = float(result.plane.normal @ up)
    top = -(result.plane.normal @ T[:3, 3] + result.plane.offset) / denom if abs(denom) > 1e-6 else float("nan")
    return Descriptors(prof, cnt, rad, gap, float(top), resample_sorted(distances, 64) if len(distances) > 1 else
                       np.full(64, np.nan))
