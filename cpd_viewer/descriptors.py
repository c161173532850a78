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
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from cpd_viewer.core import kernels
from cpd_viewer.core.diagnostics import Diagnostics, DiagnosticsBuilder
from cpd_viewer.core.geometry import knn_at, to_frame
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
    nb = knn_at(rod_points, np.arange(0, n, stride), k)  # cKDTree's neighbours, without building a tree
    flat = nb.ravel()  # rod_points[nb] and normals[nb], gathered by the kernel (~3x faster)
    Q = kernels.take_rows(np.ascontiguousarray(rod_points, np.float64), flat).reshape(*nb.shape, 3)
    M = kernels.take_rows(np.ascontiguousarray(normals, np.float64), flat).reshape(*nb.shape, 3)
    # Batched matrix products (matmul), not einsum: the same sums, ~10x faster on (m, k, 3).
    _, vec = np.linalg.eigh(M.transpose(0, 2, 1) @ M)
    axis = vec[:, :, 0]
    helper = np.where(np.abs(axis[:, [0]]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(axis, e1)
    X = Q - Q.mean(axis=1, keepdims=True)
    uv = X @ np.stack([e1, e2], axis=-1)  # (m, k, 2): the points in the plane across the axis
    r = kernels.circle_fits(np.ascontiguousarray(uv[..., 0]), np.ascontiguousarray(uv[..., 1]), 5)
    good = np.isfinite(r) & (r > 0)
    if not good.any():
        return RodRadiusEstimate(nan, nan, 0)
    q25, q50, q75 = np.percentile(r[good], [25, 50, 75])
    return RodRadiusEstimate(float(q50), float((q75 - q25) / 2), int(good.sum()))


def _circle_fits_numpy(u: np.ndarray, v: np.ndarray, iters: int = 5) -> np.ndarray:
    """The numpy reference of ``kernels.circle_fits``: (m, k) points per row -> (m,) radii."""
    A = np.stack([u, v, np.ones_like(u)], axis=-1)
    b = -(u * u + v * v)
    AtA = A.transpose(0, 2, 1) @ A + 1e-12 * np.eye(3)
    sol = np.linalg.solve(AtA, A.transpose(0, 2, 1) @ b[..., None])[..., 0]
    cx, cy = -sol[:, 0] / 2, -sol[:, 1] / 2
    r = np.sqrt(np.maximum(cx * cx + cy * cy - sol[:, 2], 0.0))
    for _ in range(iters):
        du, dv = u - cx[:, None], v - cy[:, None]
        d = np.sqrt(du * du + dv * dv) + 1e-12
        J = np.stack([-du / d, -dv / d, -np.ones_like(d)], axis=-1)
        Jt = J.transpose(0, 2, 1)
        step = np.linalg.solve(Jt @ J + 1e-9 * np.eye(3), -(Jt @ (d - r[:, None])[..., None]))[..., 0]
        cx, cy, r = cx + step[:, 0], cy + step[:, 1], r + step[:, 2]
    return r


@dataclass(frozen=True)
class ArchGap:
    """The middle arch's underside above the insulation block (template frame, mm)."""

    gap_mm: float
    """Arch underside minus block top (nan when either is not measurable)."""
    arch_axis_z_mm: float
    """Height of the arch's centerline where the gap is smallest (robust: see ``measure_arch_gap``)."""
    block_top_z_mm: float
    """Median height of the block-top points."""
    radius_mm: float
    n_arch_points: int
    n_block_points: int
    arch_xy_mm: tuple[float, float] = (float("nan"), float("nan"))
    """Where the gap is smallest: the median x, y of that bin's centerline points (template frame)."""
    n_bins: int = 0
    """Bins along x over the block with enough centerline points."""
    n_outlier_bins: int = 0
    """Bins whose median is off the arch's smooth course (leaked or stray points): left out."""
    block_spread_mm: float = float("nan")
    """Robust spread (1.4826 MAD) of the block-top points' heights (mm)."""


OUTLIER_BIN_MM = 0.5
"""A bin whose median is this far below what its neighbours predict (their mean, or a straight
line through the two on one side at the ends) is an outlier (mm). The arch's course changes by
at most ~0.1 mm in second difference over 2 mm bins."""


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
    radius. Centerline points over the block's footprint are binned along x (median per bin).
    No bare minimum: one bin of stray points (block-top points that leaked past a crop region
    become centerline points a bar radius *below* the block top) would take it. The arch's
    course over the bins is smooth, so a bin more than ``OUTLIER_BIN_MM`` below what its
    neighbours predict (3x that at the ends of the run, where the course is extrapolated), or
    without two neighbouring bins, is left out (and counted); the gap is the smallest remaining
    bin median minus the block top (median of the block-top points).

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
    bins = [
        (int(b[s]), float(np.median(z[s:e])), s, e)
        for s, e in zip(starts, ends, strict=True)
        if e - s >= min_bin_points
    ]
    zb = np.median(block_points_t[:, 2])
    spread = 1.4826 * float(np.median(np.abs(block_points_t[:, 2] - zb)))
    if not bins:
        return ArchGap(nan, nan, nan, radius_mm, int(len(arch)), int(len(block_points_t)), block_spread_mm=spread)
    med = {k: m for k, m, _, _ in bins}
    good = []
    for k, m, s0, e0 in bins:
        tol = OUTLIER_BIN_MM
        if k - 1 in med and k + 1 in med:
            pred = 0.5 * (med[k - 1] + med[k + 1])
        elif k + 1 in med and k + 2 in med:
            pred, tol = 2.0 * med[k + 1] - med[k + 2], 3.0 * OUTLIER_BIN_MM  # an end: extrapolated, laxer
        elif k - 1 in med and k - 2 in med:
            pred, tol = 2.0 * med[k - 1] - med[k - 2], 3.0 * OUTLIER_BIN_MM
        else:
            continue  # an isolated bin: nothing of the arch beside it
        if m >= pred - tol:  # only a bin far *below* its course can take the minimum
            good.append((m, s0, e0))
    if not good:
        return ArchGap(
            nan,
            nan,
            nan,
            radius_mm,
            int(len(arch)),
            int(len(block_points_t)),
            n_bins=len(bins),
            n_outlier_bins=len(bins),
            block_spread_mm=spread,
        )
    z_axis, s0, e0 = min(good)
    at = np.median(xy[s0:e0], axis=0)
    z_block = float(zb)
    return ArchGap(
        z_axis - radius_mm - z_block,
        z_axis,
        z_block,
        radius_mm,
        int(len(arch)),
        int(len(block_points_t)),
        (float(at[0]), float(at[1])),
        n_bins=len(bins),
        n_outlier_bins=len(bins) - len(good),
        block_spread_mm=spread,
    )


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
    # the nearest nominal point within max_offset_mm (a grid of that cell size: cKDTree's answer)
    dist, idx = kernels.nearest_within(
        np.ascontiguousarray(centerline_t, np.float64),
        np.ascontiguousarray(nominal_polyline_t, np.float64),
        float(max_offset_mm),
        float(max_offset_mm),
    )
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
    diagnostics: Diagnostics = field(default_factory=lambda: Diagnostics("descriptors"))
    """Plausibility of these values against the template (``check_descriptors``): a 'fail' value
    is never used as a model input; 'warn' values are used and flagged."""
    n_leaked_excluded: int = 0
    """Centerline points left out because their rod point lies on a template part (checks stage)."""

    @property
    def profile_coverage(self) -> float:
        """Fraction of the profile's bins with data."""
        return float(np.isfinite(self.profile).mean()) if len(self.profile) else 0.0

    def vector(self) -> npt.NDArray[np.float64]:
        """Flat vector: profile bins, then gap, bolt-top height, radius (NaN where unmeasured)."""
        return np.r_[self.profile, self.gap.gap_mm, self.bolt_top_z_mm, self.radius.radius_mm]


GAP_BELOW_FAIL_MM = 0.3
"""An arch underside this far below the block top is impossible (the clip rests on the block):
block points leaked into the rod set, or the bar radius is wrong (mm)."""

GAP_ABOVE_WARN_MM = 1.0
GAP_ABOVE_FAIL_MM = 5.0
"""A gap this far above the template clip's free gap (at 0 degrees) is beyond the calibrated
range (warn: a bolt backed out past 0 degrees) / impossible for a seated clip (fail) (mm)."""

RADIUS_WARN_MM = 0.3
RADIUS_FAIL_MM = 0.6
"""Measured bar radius this far from the template's (mm)."""

PROFILE_COVERAGE_FAIL = 0.5
"""Fewer profile bins with data than this fraction: the profile is not a clip's."""


@dataclass(frozen=True)
class DescriptorLimits:
    """What the template allows of the descriptors."""

    rod_radius_mm: float
    free_gap_mm: float | None
    """The template clip's arch gap at 0 degrees (its nominal centerline over the block), or None."""


_DLIMITS: dict[int, tuple[object, DescriptorLimits]] = {}


def descriptor_limits(template) -> DescriptorLimits:
    """The limits of ``template`` (cached per template object)."""
    hit = _DLIMITS.get(id(template))
    if hit is not None and hit[0] is template:
        return hit[1]
    free = None
    nominal = template.parts.get("rod_centerline")
    box = (template.midpoint_gap or {}).get("block_top_box")
    if nominal is not None and len(nominal) and box is not None:
        lo, hi = np.asarray(box["min"], float), np.asarray(box["max"], float)
        over = np.all((nominal[:, :2] >= lo[:2] - 2.0) & (nominal[:, :2] <= hi[:2] + 2.0), axis=1)
        if over.any():
            free = float(nominal[over, 2].min() - template.rod_radius_mm - 0.5 * (lo[2] + hi[2]))
    lim = DescriptorLimits(float(template.rod_radius_mm), free)
    if len(_DLIMITS) > 8:
        _DLIMITS.clear()
    _DLIMITS[id(template)] = (template, lim)
    return lim


def check_descriptors(
    gap: ArchGap,
    radius: RodRadiusEstimate,
    profile: npt.NDArray[np.float64],
    n_leaked_excluded: int,
    limits: DescriptorLimits,
) -> Diagnostics:
    """Plausibility of one scan's descriptors against the template (pass / warn / fail, reasons)."""
    diag = DiagnosticsBuilder("descriptors")
    cov = float(np.isfinite(profile).mean()) if len(profile) else 0.0
    diag.metric(
        gap_mm=gap.gap_mm,
        free_gap_mm=limits.free_gap_mm,
        radius_mm=radius.radius_mm,
        outlier_bins=gap.n_outlier_bins,
        profile_coverage=cov,
        leaked_excluded=n_leaked_excluded,
    )
    if np.isfinite(gap.gap_mm):
        if gap.gap_mm < -GAP_BELOW_FAIL_MM:
            diag.fail(
                f"the arch's underside is {-gap.gap_mm:.2f} mm below the insulation block's top: impossible "
                "(block points in the rod set, or a wrong bar radius)"
            )
        elif limits.free_gap_mm is not None and gap.gap_mm > limits.free_gap_mm + GAP_ABOVE_FAIL_MM:
            diag.fail(
                f"the arch is {gap.gap_mm:.2f} mm above the block, {gap.gap_mm - limits.free_gap_mm:.1f} mm "
                "more than this clip at 0 degrees: clip missing, lifted or not seated"
            )
        elif limits.free_gap_mm is not None and gap.gap_mm > limits.free_gap_mm + GAP_ABOVE_WARN_MM:
            diag.warn(
                f"arch gap {gap.gap_mm:.2f} mm is beyond the template clip's free gap "
                f"({limits.free_gap_mm:.2f} mm): looser than 0 degrees, outside the calibrated range"
            )
    if gap.n_outlier_bins:
        diag.warn(
            f"{gap.n_outlier_bins} bin{'s' if gap.n_outlier_bins > 1 else ''} of the arch over the block "
            "left out: off the arch's course (stray points)"
        )
    if n_leaked_excluded:
        diag.warn(f"{n_leaked_excluded} centerline points left out: their rod points lie on template parts")
    if np.isfinite(radius.radius_mm):
        dr = radius.radius_mm - limits.rod_radius_mm
        if abs(dr) > RADIUS_FAIL_MM:
            diag.fail(
                f"measured bar radius {radius.radius_mm:.2f} mm is {dr:+.2f} mm off the template's "
                f"{limits.rod_radius_mm:.2f} mm: not this clip, or the rod set is not a bar"
            )
        elif abs(dr) > RADIUS_WARN_MM:
            diag.warn(f"measured bar radius {radius.radius_mm:.2f} mm is {dr:+.2f} mm off the template's")
    else:
        diag.warn("the bar radius is not measurable; the template's is used")
    if cov < PROFILE_COVERAGE_FAIL:
        diag.fail(f"only {cov:.0%} of the clip's profile bins have centerline points")
    return diag.build()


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
    cl = extract_centerline(result.crop.rod_points, nres.normals, r, cfg_c, neighbors=nres.neighbors, k=nres.k)
    pts = cl.points
    n_leak = 0
    leak = getattr(result.checks, "leak_index", None)
    if leak is not None and len(leak):
        keep = ~np.isin(cl.source_index, leak)
        n_leak = int((~keep).sum())
        pts = pts[keep]
    cl_t = to_frame(T, pts)
    distances = -result.plane.signed_distance(pts)  # signed: depth below the bolt top
    # Block top from the preprocessed cloud (the crop removed the block from the rod points).
    mg = template.midpoint_gap or {}
    box = mg.get("block_top_box")
    if box is not None:
        lo, hi = np.asarray(box["min"], float), np.asarray(box["max"], float)
        # Only the points in the box, transformed in one pass (not the whole cloud: ~1 M points);
        # the crop stage has listed them (its pass tests the same box the same way) when it knew it.
        pre, cr = result.preprocess, result.crop
        listed = cr.collect is not None and np.array_equal(cr.collect.min, lo) and np.array_equal(cr.collect.max, hi)
        block = kernels.to_frame_in_box_at(
            np.ascontiguousarray(pre.source, np.float64),
            cr.collected_index if listed and cr.collected_index is not None else pre.index,
            np.ascontiguousarray(T[:3, :3]),
            np.ascontiguousarray(T[:3, 3]),
            lo,
            hi,
        )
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
    from cpd_viewer.pipeline import bolt_top_height

    top = bolt_top_height(T, result.plane)  # at the bolt axis, template frame
    diag = check_descriptors(gap, rad, prof, n_leak, descriptor_limits(template))
    return Descriptors(
        prof,
        cnt,
        rad,
        gap,
        float(top),
        resample_sorted(distances, 64) if len(distances) > 1 else np.full(64, np.nan),
        diag,
        n_leak,
    )
