"""Stage 2, registration: place the fastener template on the scan.

Method 'features' (default), for a template with an axis part (the bolt: a flat round top on
the template's z axis) and a plane part (the base plate: its top is the template's z = 0).
Every coarse step works in the frame of what was measured before it, so a tilted fastener is
handled as well as a level one:

1. plate plane: sequential MSAC over a wide height band in a ring around the nominal axis gives
   near-level plane candidates (the plate, and with the fastener tilted towards the rail, the
   rail foot's 1:4 top can be as level and as large), most supported first;
2. axis, in the plate frame of a candidate: the bolt head's flat top is the highest plateau near
   the expected axis that is a full disk of the template top's radius and level in that frame
   (a candidate in which it is not level is not the plate: the next one is tried); its centre
   comes from its rim (a trimmed circle through the outermost point of each angular sector: the
   centroid is biased where one side of the rim loses pixels to flying pixels);
3. iterate: the plate is refitted around that axis, the frame corrected, the top found again in
   it, until the axis stops moving (~2 iterations);
4. yaw: with axis and plane fixed only the yaw about the bolt axis is left. It is read from the
   base plate's outline: plate-top points on a downward step (or the edge of the data) with no
   taller part nearby are matched to the long edges of the plate template's convex hull, first
   on a yaw grid (``coarse_yaw_step_deg``, +-``coarse_yaw_range_deg`` + 3), then by straight-line
   fits to each edge's outermost points (a few iterations);
5. check: the registration parts' points are compared with the scan: fitness (inlier fraction
   within ``max_correspondence_mm``) and inlier RMSE; a low fitness, a high RMSE or an absurd
   pose is a failed stage, never a garbage pose.

Why not ICP on the whole template: the bolt sinks with its angle (2.25 mm at 270 degrees), the
insulation block and the clip sit +-1 mm / +-1 degree off nominal, and the template's flat
regions make point-to-point ICP slide slowly (hundreds of iterations) while point-to-plane ICP
slides sideways (../shared/notes/performance.md). The three cues above each come from one rigid
part of the fastener frame.

Method 'icp' (any template): the bolt-top translation seed, a grid of yaw seeds each running a
short ICP, then point-to-point ICP at 2x and 1x ``max_correspondence_mm``.

The scan points come from the preprocess stage's lattice sample (every s-th row and column of
an organized scan at full resolution, ~300 k points), so straight edges keep their
full-resolution position. Known answers (``tests/core/test_registration_tilt.py``, synthetic
scans at 640 x 512 px): at +-5 degrees of tilt about each axis, +-20 mm and +-15 degrees of yaw,
on the round WJ-8 head and on hex heads with a 30 degree chamfer (flange or washer), the bolt
axis is within 0.1 mm (0.02-0.06 mm typical) and the yaw within 0.1 degree on every scan.

``T_scan_template`` maps template-frame points into the scan: ``p_scan = T_scan_template @ p``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy import ndimage
from scipy.spatial import ConvexHull, cKDTree

from cpd_viewer.config import RegistrationConfig
from cpd_viewer.core import kernels
from cpd_viewer.core.diagnostics import Diagnostics, DiagnosticsBuilder
from cpd_viewer.core.geometry import (
    kabsch,
    rotation_angle_deg,
    stride_subsample,
    voxel_downsample,
    yaw_about_z,
)
from cpd_viewer.types import Points, Transform, rotation_about, transform_points

# ----------------------------------------------------------------------------------------------
# Point-to-point ICP (the 'icp' method, and a public building block)


@dataclass(frozen=True)
class IcpResult:
    """Point-to-point ICP of ``source`` onto ``target``."""

    T_target_source: Transform
    converged: bool
    iterations: int
    rmse: float
    """RMS distance of inlier pairs (mm)."""
    fitness: float
    """Inlier fraction of source points (pairs within the correspondence distance)."""


def icp_point_to_point(
    source: Points,
    target: Points | cKDTree,
    T_init: Transform,
    *,
    max_correspondence: float,
    max_iterations: int = 30,
    tolerance: float = 1e-6,
    target_points: Points | None = None,
) -> IcpResult:
    """Classic ICP (closest point, Kabsch) with a hard correspondence distance.

    Args:
        source: (N, 3) moving points (source frame).
        target: (M, 3) fixed points, or a prebuilt ``cKDTree`` over them (then pass
            ``target_points`` too).
        T_init: initial ``T_target_source``.
        max_correspondence: pairs farther apart than this are ignored (target units).
        tolerance: stop when the update moves points by less than ``tolerance * max_correspondence``.
    """
    if isinstance(target, cKDTree):
        tree = target
        tgt = target_points if target_points is not None else tree.data
    else:
        tree = cKDTree(target)
        tgt = target
    T = np.array(T_init, dtype=np.float64)
    extent = float(np.linalg.norm(source.max(axis=0) - source.min(axis=0))) if len(source) else 1.0
    converged = False
    it = 0
    for it in range(1, max_iterations + 1):
        moved = transform_points(T, source)
        dist, nn = tree.query(moved, k=1, distance_upper_bound=max_correspondence)
        inl = np.isfinite(dist)
        if inl.sum() < 3:
            break
        dT = kabsch(moved[inl], tgt[nn[inl]])
        T = dT @ T
        # Largest displacement the update causes on the source's extent.
        step = np.linalg.norm(dT[:3, 3]) + np.radians(rotation_angle_deg(dT[:3, :3])) * extent
        if step < tolerance * max_correspondence:
            converged = True
            break
    moved = transform_points(T, source)
    dist, _ = tree.query(moved, k=1, distance_upper_bound=max_correspondence)
    inl = np.isfinite(dist)
    rmse = float(np.sqrt(np.mean(dist[inl] ** 2))) if inl.any() else float("inf")
    return IcpResult(T, converged, it, rmse, float(inl.mean()) if len(inl) else 0.0)


def icp_multiscale(
    source: Points,
    target: Points,
    T_init: Transform,
    schedule: list[tuple[float, float, int]] | tuple[tuple[float, float, int], ...],
) -> IcpResult:
    """Coarse-to-fine ICP: for each (voxel, max_correspondence, max_iterations) in ``schedule``,
    both clouds are voxel-downsampled (0 keeps every point) and ICP continues from the last pose.
    The reported fitness/RMSE are those of the last level."""
    T = np.asarray(T_init, dtype=np.float64)
    res = IcpResult(T, False, 0, float("inf"), 0.0)
    total = 0
    for voxel, dist, iters in schedule:
        s = voxel_downsample(source, voxel)[0] if voxel > 0 else source
        t = voxel_downsample(target, voxel)[0] if voxel > 0 else target
        res = icp_point_to_point(s, t, T, max_correspondence=dist, max_iterations=iters)
        T = res.T_target_source
        total += res.iterations
    return IcpResult(T, res.converged, total, res.rmse, res.fitness)


# ----------------------------------------------------------------------------------------------
# What registration needs from a template


@dataclass(frozen=True)
class RegistrationModel:
    """A template prepared for registration (template frame, mm). Build with ``prepare_model``."""

    fit_points: Points
    """(M, 3) points the fitness/RMSE check (and the 'icp' method) uses: the registration
    parts except the axis part (which moves with the bolt angle), deterministic subsample."""
    icp_points: Points
    """(M', 3) all registration parts (the 'icp' method's template)."""
    axis_top_z: float | None = None
    """Height of the axis part's flat round top (None: no axis part)."""
    axis_top_radius_mm: float = 0.0
    """Radius of that top."""
    axis_travel_mm: float = 0.0
    """How far the axis part may sink below its template height (mm): thread pitch x max angle / 360."""
    plane_radius_mm: tuple[float, float] = (0.0, 0.0)
    """Radial range (about the template z axis) of the plane part's points, mm."""
    outline: npt.NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 4)))
    """(E, 4) long edges (ax, ay, bx, by) of the plane part's convex hull, counter-clockwise."""
    bolt_top_box: tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]] | None = None
    """'icp': template-frame box around the bolt's upper surface, for the translation seed."""

    @property
    def has_features(self) -> bool:
        """True when the 'features' method can run (axis and plane parts, >= 2 outline edges)."""
        return self.axis_top_z is not None and len(self.outline) >= 2


def _hull_edges(xy: Points, min_length: float, merge_deg: float = 2.0) -> npt.NDArray[np.float64]:
    """(E, 4) edges of the 2D convex hull of ``xy`` (CCW), nearly collinear ones merged,
    shorter than ``min_length`` dropped."""
    if len(xy) < 3:
        return np.zeros((0, 4))
    v = xy[ConvexHull(xy).vertices]
    segs: list[list[np.ndarray]] = []
    for i in range(len(v)):
        a, b = v[i], v[(i + 1) % len(v)]
        if np.linalg.norm(b - a) < 1e-9:
            continue
        if segs:
            pa, pb = segs[-1]
            if _angle_between(pb - pa, b - a) < merge_deg:
                segs[-1] = [pa, b]
                continue
        segs.append([a, b])
    if len(segs) > 1 and _angle_between(segs[-1][1] - segs[-1][0], segs[0][1] - segs[0][0]) < merge_deg:
        segs[0] = [segs[-1][0], segs[0][1]]
        segs.pop()
    out = [np.r_[a, b] for a, b in segs if np.linalg.norm(b - a) >= min_length]
    return np.array(out, dtype=np.float64).reshape(-1, 4)


def _angle_between(u: np.ndarray, v: np.ndarray) -> float:
    return float(abs(np.degrees(np.arctan2(u[0] * v[1] - u[1] * v[0], u @ v))))


def prepare_model(
    parts: dict[str, Points],
    registration_parts: tuple[str, ...] | list[str],
    *,
    axis_part: str | None = None,
    plane_part: str | None = None,
    axis_travel_mm: float = 0.0,
    template_points: int = 3000,
    bolt_top_box: tuple[npt.ArrayLike, npt.ArrayLike] | None = None,
) -> RegistrationModel:
    """Prepare a template's parts for ``register``.

    Args:
        parts: part name -> (N, 3) template-frame points.
        registration_parts: parts the fit is checked against (and the 'icp' method uses).
        axis_part: the part with a flat round top centred on the template z axis (the bolt).
        plane_part: the part whose top is the template's z = 0 plane (the base plate).
        axis_travel_mm: how far the axis part may sink with the bolt angle.
        bolt_top_box: template-frame box around the bolt's upper surface ('icp' seed).
    """
    reg = [n for n in registration_parts if n in parts]
    icp_pts = np.concatenate([parts[n] for n in reg], axis=0) if reg else np.zeros((0, 3))
    fit_names = [n for n in reg if n != axis_part] or reg
    fit_all = np.concatenate([parts[n] for n in fit_names], axis=0) if fit_names else np.zeros((0, 3))
    fit = fit_all[stride_subsample(len(fit_all), template_points)]
    box = None if bolt_top_box is None else (np.asarray(bolt_top_box[0], float), np.asarray(bolt_top_box[1], float))
    top_z = None
    top_r = 0.0
    if axis_part is not None and axis_part in parts and len(parts[axis_part]) >= 10:
        a = parts[axis_part]
        zmax = float(a[:, 2].max())
        top = a[a[:, 2] > zmax - 0.5]
        r = np.hypot(top[:, 0], top[:, 1])
        if len(top) >= 10 and r.max() > 3.0:
            top_z, top_r = zmax, float(np.percentile(r, 99.5))
    outline = np.zeros((0, 4))
    r_range = (0.0, 0.0)
    if plane_part is not None and plane_part in parts and len(parts[plane_part]) >= 10:
        p = parts[plane_part]
        xy = p[np.abs(p[:, 2]) < 1.0, :2]
        if len(xy) >= 10:
            rr = np.hypot(xy[:, 0], xy[:, 1])
            r_range = (float(np.percentile(rr, 1)), float(np.percentile(rr, 99)))
            span = float(np.max(xy.max(axis=0) - xy.min(axis=0)))
            outline = _hull_edges(xy, min_length=max(10.0, 0.15 * span))
    return RegistrationModel(
        fit_points=np.ascontiguousarray(fit, dtype=np.float64),
        icp_points=np.ascontiguousarray(icp_pts, dtype=np.float64),
        axis_top_z=top_z,
        axis_top_radius_mm=top_r,
        axis_travel_mm=float(axis_travel_mm),
        plane_radius_mm=r_range,
        outline=outline,
        bolt_top_box=box,
    )


# ----------------------------------------------------------------------------------------------
# The result


@dataclass(frozen=True)
class RegistrationResult:
    T_scan_template: Transform
    """Template frame -> scan frame."""
    converged: bool
    iterations: int
    """Fine iterations: yaw refinements ('features') or ICP iterations, all stages ('icp')."""
    rmse: float
    """Inlier RMS distance at ``max_correspondence_mm`` (mm)."""
    fitness: float
    """Inlier fraction of the check's template points at ``max_correspondence_mm``."""
    coarse_yaw_deg: float
    """Yaw (about the template z axis) of the coarse result relative to nominal, degrees."""
    coarse_offset_mm: npt.NDArray[np.float64]
    """Translation of the coarse result from the nominal pose (template frame, mm)."""
    correction_from_nominal_deg: float
    """Rotation between the nominal pose and the result (degrees)."""
    correction_from_nominal_mm: float
    """Distance between the nominal and registered template origins (mm)."""
    aligned: Points
    """The template points checked, moved by ``T_scan_template`` (scan frame) for drawing."""
    n_scan_points: int
    """Scan points registration looked at."""
    diagnostics: Diagnostics
    T_coarse: Transform | None = None
    """The coarse result ('features': axis, plane and the best yaw of the grid; 'icp': the best
    seed after its short ICP), template frame -> scan frame."""
    method: str = "features"
    yaw_deg: float = 0.0
    """Yaw of the result about the template z axis relative to nominal (degrees)."""
    tilt_deg: float = 0.0
    """Tilt of the result's z axis from the nominal one (degrees)."""

    @property
    def ok(self) -> bool:
        return self.diagnostics.ok


# ----------------------------------------------------------------------------------------------
# 'features' steps (all in the nominal template frame N: p_N = T_nom^-1 p_scan)


def _rot_z_to(n: np.ndarray) -> np.ndarray:
    """The smallest rotation taking +z to the unit vector ``n``."""
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, n)
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        return np.eye(3) if n[2] > 0 else np.diag([1.0, -1.0, -1.0])
    return rotation_about(v, float(np.arctan2(s, float(z @ n))))


def _frame(T: Transform) -> tuple[np.ndarray, np.ndarray]:
    return np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3])


def _find_axis(src: Points, T_frame: Transform, model: RegistrationModel, search_mm: float,
               centre: tuple[float, float] = (0.0, 0.0), window_mm: float = 0.75,
               max_tilt_deg: float | None = None) -> tuple[np.ndarray, float, int, float] | str:
    """Centre (x, y) and height of the axis part's flat top in the frame ``T_frame`` (scan <-
    frame), its point count and the RMS radius of those points relative to a full disk's; or
    why it was not found.

    Plateaus are the peaks of the height histogram within ``search_mm`` + the top's radius of
    ``centre`` (the bolt head's top, the washer, ...); the highest one that is a full disk of the
    top's radius wins. In the plate frame (z along the plate normal) the top is level, so a
    narrow ``window_mm`` takes the flat top and nothing of a chamfer or the head's rim, and a
    top tilted more than ``max_tilt_deg`` in it says the frame is not the plate's."""
    assert model.axis_top_z is not None
    R = model.axis_top_radius_mm
    zt = model.axis_top_z
    Rn, tn = _frame(T_frame)
    cand = kernels.cylinder_select(src, Rn, tn, float(centre[0]), float(centre[1]), 0.0, R + search_mm,
                                   zt - model.axis_travel_mm - 8.0, zt + 8.0, 1)
    if len(cand) < 30:
        return f"no points at the bolt top's height within {search_mm + R:.0f} mm of the expected bolt axis"
    lo = float(cand[:, 2].min())
    hist = np.bincount(((cand[:, 2] - lo) / 0.5).astype(np.int64))
    smooth = hist + np.r_[hist[1:], 0] + np.r_[0, hist[:-1]]
    pad = np.r_[-1, smooth, -1]
    peaks = [b for b in range(len(smooth)) if smooth[b] >= 0.25 * smooth.max()
             and smooth[b] >= pad[b] and smooth[b] > pad[b + 2]]
    reason = "no flat plateau at the bolt top's height"
    for b in sorted(peaks, reverse=True)[:4]:
        found = _disk_at(cand, lo + 0.5 * (b + 0.5), R, window_mm, max_tilt_deg)
        if isinstance(found, str):
            reason = found
            continue
        if 0.85 < found[3] < 1.1:
            return found
        reason = f"the plateau found is not a full disk of radius {R:.1f} mm (radial fill {found[3]:.2f})"
    return reason


def _disk_at(cand: Points, z_level: float, R: float, window_mm: float = 0.75,
             max_tilt_deg: float | None = None) -> tuple[np.ndarray, float, int, float] | str:
    """The disk of radius R at height ~z_level in ``cand``: centre, height, points, radial fill."""
    top = cand[np.abs(cand[:, 2] - z_level) < 1.0]
    if len(top) < 30:
        return "no flat plateau at the bolt top's height"
    z_level = float(np.median(top[:, 2]))
    top = cand[np.abs(cand[:, 2] - z_level) < window_mm]
    if len(top) < 30:
        return "no flat plateau at the bolt top's height"
    # Centroid of the plateau points within R + 3 of the centre (the whole top, nothing else at
    # that height nearby), re-centred until it settles. (A circle smaller than the top would
    # leave any centre inside it a fixed point.)
    c = np.median(top[:, :2], axis=0)
    r_out = R + 3.0
    sel = top
    for _ in range(10):
        d2 = ((top[:, :2] - c) ** 2).sum(axis=1)
        sel = top[d2 < r_out**2]
        if len(sel) < 30:
            return "the plateau at the bolt top's height is not a disk of the bolt's size"
        c_new = sel[:, :2].mean(axis=0)
        moved = float(np.linalg.norm(c_new - c))
        c = c_new
        if moved < 0.001:
            break
    rms_r = float(np.sqrt(((sel[:, :2] - c) ** 2).sum(axis=1).mean()))
    fill = rms_r / (R / np.sqrt(2.0))  # 1 for a full disk of the template's radius
    # A disk ends at its radius: few plateau points in a ring just outside it.
    d2 = ((top[:, :2] - c) ** 2).sum(axis=1)
    ring = int(((d2 > (R + 3.0) ** 2) & (d2 < (R + 7.0) ** 2)).sum())
    if ring > 0.2 * len(sel) * ((R + 7.0) ** 2 - (R + 3.0) ** 2) / R**2:
        return "the plateau at the bolt top's height extends beyond the bolt head (not the bolt?)"
    if max_tilt_deg is not None:
        # The head's top is parallel to the plate: in a true plate frame it is level. (A slab of
        # a tilted plane is still that plane: the fit sees the tilt even through a narrow window.)
        A = np.c_[sel[:, 0] - c[0], sel[:, 1] - c[1], np.ones(len(sel))]
        ab = np.linalg.lstsq(A, sel[:, 2], rcond=None)[0][:2]
        tilt = float(np.degrees(np.arctan(np.hypot(*ab))))
        if tilt > max_tilt_deg:
            return f"the bolt top is tilted {tilt:.1f} degrees from the plane taken for the base plate"
    return _rim_centre(sel, c, R), float(np.median(sel[:, 2])), len(sel), fill


def _rim_centre(sel: Points, c: np.ndarray, R: float, n_bins: int = 90) -> np.ndarray:
    """The top's centre from its rim: the outermost plateau point in each of ``n_bins`` angular
    sectors about ``c``, a trimmed least-squares circle through them.

    The centroid of the plateau is biased where the rim loses pixels on one side only (flying
    pixels next to the lit washer, none next to the head's shadow: 0.05 mm on the WJ-8 head);
    the outermost point of a sector survives a few lost rim pixels. Falls back to ``c`` when too
    few sectors are filled or the circle disagrees with ``c`` by more than 1 mm."""
    d = sel[:, :2] - c
    ang = np.arctan2(d[:, 1], d[:, 0])
    r = np.hypot(d[:, 0], d[:, 1])
    b = np.minimum(((ang + np.pi) / (2 * np.pi) * n_bins).astype(np.int64), n_bins - 1)
    order = np.lexsort((-r, b))
    first = np.r_[True, b[order][1:] != b[order][:-1]]
    rim = sel[order[first], :2]
    if len(rim) < 0.7 * n_bins:
        return c
    keep = np.ones(len(rim), bool)
    cc = c.copy()
    for _ in range(4):
        q = rim[keep]
        A = np.c_[2 * q, np.ones(len(q))]  # x^2 + y^2 = 2 a x + 2 b y + k
        sol = np.linalg.lstsq(A, (q**2).sum(axis=1), rcond=None)[0]
        cc = sol[:2]
        rad = np.sqrt(max(sol[2] + cc @ cc, 0.0))
        res = np.hypot(*(rim - cc).T) - rad
        sigma = 1.4826 * float(np.median(np.abs(res[keep]))) + 1e-3
        new = np.abs(res) < 3.0 * sigma
        if (new == keep).all() or new.sum() < 0.5 * n_bins:
            break
        keep = new
    if not np.isfinite(cc).all() or float(np.linalg.norm(cc - c)) > 1.0 or abs(rad - R) > 0.25 * R:
        return c
    return cc


def _fit_plate(src: Points, T_nom: Transform, c: np.ndarray, z_top: float,
               model: RegistrationModel) -> tuple[np.ndarray, int, float] | str:
    """Plane z = a x + b y + d (nominal frame) of the base-plate top around the axis: (a, b, d),
    inliers, RMS residual."""
    assert model.axis_top_z is not None
    # The top sits axis_top_z above the plate, minus up to axis_travel_mm of sinking.
    z0 = z_top - model.axis_top_z + 0.5 * model.axis_travel_mm
    r_lo, r_hi = model.plane_radius_mm
    r_lo = max(r_lo + 2.0, model.axis_top_radius_mm + 2.0)
    band = 0.5 * model.axis_travel_mm + 4.0
    Rn, tn = _frame(T_nom)
    p = kernels.cylinder_select(src, Rn, tn, float(c[0]), float(c[1]), r_lo, r_hi, z0 - band, z0 + band, 1)
    if len(p) > 8000:
        p = p[:: len(p) // 8000 + 1]
    if len(p) < 50:
        return "too few points on the base plate around the bolt"
    p = p[np.abs(p[:, 2] - np.median(p[:, 2])) < 1.0]
    coef = np.zeros(3)
    rms = float("inf")
    for _ in range(5):
        if len(p) < 30:
            return "the base plate around the bolt is not planar"
        A = np.c_[p[:, 0], p[:, 1], np.ones(len(p))]
        coef = np.linalg.lstsq(A, p[:, 2], rcond=None)[0]
        res = p[:, 2] - A @ coef
        sigma = 1.4826 * float(np.median(np.abs(res)))
        rms = float(np.sqrt(np.mean(res**2)))
        keep = np.abs(res) < max(3.0 * sigma, 0.03)
        if keep.all():
            break
        p = p[keep]
    return coef, len(p), rms


def _outline_points(src: Points, T_scan_plate: Transform, half_extent: float, cell: float, band: float,
                    high_mm: float = 2.0, clear_mm: float = 5.0) -> Points:
    """2D plate-top points (|z| < band in the plate frame) on the outer outline: in a grid cell at
    the border of the plate region, with no point higher than ``high_mm`` within ``clear_mm``
    (so the borders of taller parts and of their shadows do not count)."""
    n = int(np.ceil(2 * half_extent / cell))
    Rp, tp = _frame(T_scan_plate)
    g_plate, g_high, xy, cells = kernels.plate_grid(src, Rp, tp, -half_extent, -half_extent, cell, n, n, band, high_mm)
    # Closing (5 x 5) fills the gaps of a thinned sample (and narrow shadows) inside the plate
    # region; square filters are separable: max/min filters instead of generic morphology.
    g_p = ndimage.minimum_filter(ndimage.maximum_filter(g_plate.reshape(n, n), size=5, mode="constant", cval=0),
                                 size=5, mode="constant", cval=1)
    r = int(np.ceil(clear_mm / cell))
    g_h = ndimage.maximum_filter(g_high.reshape(n, n), size=2 * r + 1, mode="constant", cval=0)
    inner = ndimage.minimum_filter(g_p, size=3, mode="constant", cval=1)
    edge = ((g_p > 0) & (inner == 0) & (g_h == 0)).ravel()
    return np.ascontiguousarray(xy[edge[cells]])


def _seg_assign(p: Points, segs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest segment of each 2D point and the distance to it."""
    a = segs[:, None, :2]
    u = segs[:, None, 2:] - a
    t = np.clip(np.einsum("eij,eij->ei", p[None] - a, u) / np.einsum("eij,eij->ei", u, u), 0.0, 1.0)
    d = np.linalg.norm(p[None] - (a + t[..., None] * u), axis=2)
    k = np.argmin(d, axis=0)
    return k, d[k, np.arange(len(p))]


def _rot2(yaw_deg: float) -> np.ndarray:
    a = np.radians(yaw_deg)
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def _edge_angles(p: Points, segs: np.ndarray, yaw_deg: float, strip: float = 3.0, bin_mm: float = 1.0,
                 min_bins: int = 15) -> tuple[list[float], list[float]]:
    """Per outline edge: the angle (degrees) of a robust line through the outermost points of
    the points assigned to it (after rotating them by -yaw), and a weight (points x length^2)."""
    q = p @ _rot2(-yaw_deg).T
    k, d = _seg_assign(q, segs)
    angles: list[float] = []
    weights: list[float] = []
    for e, (ax, ay, bx, by) in enumerate(segs):
        s = q[(k == e) & (d < strip)]
        if len(s) < min_bins:
            continue
        a = np.array([ax, ay])
        L = float(np.hypot(bx - ax, by - ay))
        u = np.array([bx - ax, by - ay]) / L
        nrm = np.array([u[1], -u[0]])  # outward for a counter-clockwise hull
        t = (s - a) @ u
        o = (s - a) @ nrm
        b = np.floor(t / bin_mm).astype(np.int64)
        order = np.lexsort((-o, b))
        bs = b[order]
        first = np.empty(len(bs), bool)
        first[0] = True
        np.not_equal(bs[1:], bs[:-1], out=first[1:])
        tt, oo = t[order][first], o[order][first]
        if len(tt) < min_bins:
            continue
        slope = 0.0
        for _ in range(5):  # straight line o = slope * t + c, trimmed at 3 robust sigmas
            tm, om = tt.mean(), oo.mean()
            dt = tt - tm
            slope = float(dt @ (oo - om) / max(float(dt @ dt), 1e-12))
            res = oo - om - slope * dt
            sigma = 1.4826 * float(np.median(np.abs(res))) + 1e-3
            keep = np.abs(res) < 3.0 * sigma
            if keep.all() or keep.sum() < min_bins:
                break
            tt, oo = tt[keep], oo[keep]
        if len(tt) < min_bins or float(np.ptp(tt)) < 0.3 * L:
            continue
        angles.append(float(np.degrees(np.arctan(slope))))
        weights.append(len(tt) * L**2)
    return angles, weights


def _plate_planes(src: Points, T_nom: Transform, model: RegistrationModel, cfg: RegistrationConfig,
                  max_planes: int = 3) -> list[tuple[np.ndarray, float, int]] | str:
    """Candidates for the base plate's top plane, found before anything else: (unit normal,
    offset ``d`` of ``n . p = d``, inliers) in the nominal frame, most supported first.

    Points of a wide height band around the nominal plate (the pose may be
    ``coarse_translation_range_mm`` off and tilted up to ``max_tilt_deg``), in a ring around the
    nominal axis that leaves out the bolt and washer. Sequential MSAC: the best near-level plane
    (hypotheses within ``max_tilt_deg`` of level), refitted by trimmed least squares, its inliers
    removed, the next one... The plate is not always the best supported: with the fastener tilted,
    the rail foot's 1:4 top can be as level and as large; the caller tries them in order and keeps
    the first on which the bolt head's top is a level full disk."""
    assert model.axis_top_z is not None
    r_lo = model.axis_top_radius_mm + 10.0
    r_hi = max(model.plane_radius_mm[1], r_lo + 20.0)
    band = 5.0 + r_hi * float(np.tan(np.radians(cfg.max_tilt_deg))) + 0.25 * cfg.coarse_translation_range_mm
    Rn, tn = _frame(T_nom)
    p = kernels.cylinder_select(src, Rn, tn, 0.0, 0.0, r_lo, r_hi, -band, band, 1)
    if len(p) < 100:
        return "too few points at the base plate's height around the expected bolt"
    if len(p) > 8000:
        p = p[:: len(p) // 8000 + 1]
    rng = np.random.default_rng(0)
    cos_max = float(np.cos(np.radians(cfg.max_tilt_deg + 2.0)))
    thr = 0.6
    out: list[tuple[np.ndarray, float, int]] = []
    for _ in range(max_planes):
        if len(p) < 100:
            break
        # 300 hypotheses at once: normals of random triples, the near-level ones scored by the
        # MSAC cost over all points (one matrix product); the first of the cheapest wins.
        ijk = rng.integers(0, len(p), size=(300, 3))
        nrm_all = np.cross(p[ijk[:, 1]] - p[ijk[:, 0]], p[ijk[:, 2]] - p[ijk[:, 0]])
        ln = np.linalg.norm(nrm_all, axis=1)
        ok = ln >= 1e-6
        nrm_all = nrm_all[ok] / ln[ok, None]
        nrm_all *= np.where(nrm_all[:, 2] < 0, -1.0, 1.0)[:, None]
        level = nrm_all[:, 2] >= cos_max
        nrm_all, first = nrm_all[level], p[ijk[ok, 0][level]]
        if not len(nrm_all):
            break
        d_all = np.einsum("ij,ij->i", nrm_all, first)
        res = p @ nrm_all.T - d_all
        cost = np.minimum(res * res, thr * thr).sum(axis=0)
        b = int(np.argmin(cost))
        nrm, d = nrm_all[b], float(d_all[b])
        keep = np.abs(p @ nrm - d) < thr
        for _ in range(4):
            inl = p[keep]
            if len(inl) < 50:
                break
            c = inl.mean(axis=0)
            _, _, vt = np.linalg.svd(inl - c, full_matrices=False)
            nrm = vt[2] if vt[2, 2] > 0 else -vt[2]
            d = float(nrm @ c)
            res = inl @ nrm - d
            sigma = 1.4826 * float(np.median(np.abs(res))) + 1e-3
            new = np.abs(p @ nrm - d) < max(3.0 * sigma, 0.05)
            if (new == keep).all():
                break
            keep = new
        if keep.sum() < 50:
            break
        out.append((nrm, d, int(keep.sum())))
        p = p[np.abs(p @ nrm - d) >= 2.0]  # this plane's points (and a margin) are done
    if not out:
        return "no level plane at the base plate's height"
    return out


def _plate_frame(n: np.ndarray, d: float, at_xy: tuple[float, float] = (0.0, 0.0)) -> Transform:
    """T_frame_plate: z along the plate normal ``n`` (``n . p = d`` in the frame), origin where
    the line through (x, y) = ``at_xy`` along ``n`` meets the plane."""
    p0 = np.array([at_xy[0], at_xy[1], 0.0])
    origin = p0 + (d - float(n @ p0)) * n
    T = np.eye(4)
    T[:3, :3] = _rot_z_to(n)
    T[:3, 3] = origin
    return T


def _axis_in_plate_frame(src: Points, T_nom: Transform, T_np: Transform, model: RegistrationModel,
                         cfg: RegistrationConfig) -> tuple[Transform, int, float, int, float, int, float] | str:
    """From a plate-plane frame ``T_np`` (nominal frame <- plate frame): find the bolt head's
    top in it (level there), refit the plate around that axis, and repeat in the corrected
    frame until the axis stops moving. Returns (T_np with its origin on the axis, top points,
    fill, plate points, plate RMS, iterations, last move) or the reason it failed."""
    search = cfg.coarse_translation_range_mm + 8.0
    n_top, fill, rms_plate, n_plate = 0, 0.0, 0.0, 0
    moved = np.inf
    it = 0
    for it in range(4):
        found = _find_axis(src, T_nom @ T_np, model, search, (0.0, 0.0), window_mm=0.4 if it else 0.75,
                           max_tilt_deg=1.5)
        if isinstance(found, str):
            return f"bolt axis: {found}"
        c, z_top, n_top, fill = found
        plate = _fit_plate(src, T_nom @ T_np, c, z_top, model)
        if isinstance(plate, str):
            return f"plate plane: {plate}"
        (a, b, dd), n_plate, rms_plate = plate
        n_loc = np.array([-a, -b, 1.0]) / np.sqrt(a * a + b * b + 1.0)  # plate normal, plate frame
        # Where the axis (through the top's centre along the corrected normal) meets the plate.
        p0 = np.array([c[0], c[1], z_top])
        s_ = (a * p0[0] + b * p0[1] + dd - p0[2]) / (n_loc[2] - a * n_loc[0] - b * n_loc[1])
        origin = p0 + s_ * n_loc
        T_corr = np.eye(4)
        T_corr[:3, :3] = _rot_z_to(n_loc)
        T_corr[:3, 3] = origin
        T_np = T_np @ T_corr
        moved = float(np.linalg.norm(origin)) + float(np.degrees(np.arccos(np.clip(n_loc[2], -1.0, 1.0)))) * 0.1
        search = 3.0  # the axis is at the origin now: look only near it
        if moved < 0.002:
            break
    return T_np, n_top, fill, n_plate, rms_plate, it + 1, moved


def _register_features(src: Points, T_nom: Transform, model: RegistrationModel, cfg: RegistrationConfig,
                       diag: DiagnosticsBuilder) -> tuple[Transform, Transform, int, bool] | None:
    """T_nominal_template (fine and coarse), iterations, converged; None after ``diag.fail``.

    Every step works in the frame of what was measured before it: the plate plane first (in the
    nominal frame), the bolt head's top in the plate frame (where it is level), the plate refitted
    around that axis, the top found again in the corrected frame, until the axis stops moving;
    then the yaw from the plate's outline in the final plate frame."""
    planes = _plate_planes(src, T_nom, model, cfg)
    if isinstance(planes, str):
        diag.fail(f"plate plane: {planes}")
        return None
    found_axis: tuple | str = "no plane tried"
    for k, (n0, d0, n_plane) in enumerate(planes):
        found_axis = _axis_in_plate_frame(src, T_nom, _plate_frame(n0, d0), model, cfg)
        if not isinstance(found_axis, str):
            break
    if isinstance(found_axis, str):
        diag.fail(found_axis)
        return None
    T_np, n_top, fill, n_plate, rms_plate, iters, moved = found_axis
    diag.metric(plate_plane_points=n_plane, plate_plane_candidate=k, axis_xy_mm=[round(float(v), 3) for v in T_np[:2, 3]],
                axis_top_points=n_top, axis_top_fill=round(fill, 3), plate_points=n_plate, plate_rms_mm=rms_plate,
                axis_iterations=iters, axis_last_move_mm=round(moved, 4))
    Rc = T_np[:3, :3]
    origin = T_np[:3, 3]
    T_np = np.eye(4)  # nominal frame <- plate frame at yaw 0
    T_np[:3, :3] = Rc
    T_np[:3, 3] = origin

    # Spacing of the scan sample (from the top's count) sets the outline grid's cell.
    spacing = float(np.sqrt(np.pi * model.axis_top_radius_mm**2 / max(n_top, 1)))
    cell = max(cfg.outline_cell_mm, 2.2 * spacing)
    # The grid covers the outline at any yaw: its farthest vertex from the axis, plus a margin.
    half = float(np.hypot(model.outline[:, 0::2], model.outline[:, 1::2]).max()) + 10.0
    edge = _outline_points(src, T_nom @ T_np, half, cell, band=max(0.75, 3 * rms_plate))
    if len(edge) > 3000:
        edge = edge[:: len(edge) // 3000 + 1]
    diag.metric(outline_points=len(edge), outline_cell_mm=round(cell, 3))
    if len(edge) < 50:
        diag.fail("plate outline: too few points on the base plate's outer edges")
        return None
    # Coarse yaw: score the outline edges on a grid.
    rng_deg = cfg.coarse_yaw_range_deg + 3.0
    step = cfg.coarse_yaw_step_deg
    yaws = np.arange(-rng_deg, rng_deg + 0.5 * step, step)
    sub = edge[:: max(1, len(edge) // 600)]
    scores = kernels.outline_scores(np.ascontiguousarray(sub), model.outline, np.radians(yaws), 2.0 * cell + 0.5)
    y0 = float(yaws[int(np.argmax(scores))])
    fine = y0 + np.arange(-step, step + 1e-9, step / 8.0)
    fs = kernels.outline_scores(np.ascontiguousarray(sub), model.outline, np.radians(fine), cell + 0.25)
    y0 = float(fine[int(np.argmax(fs))])
    peak = float(fs.max()) / len(sub)
    diag.metric(coarse_outline_score=round(peak, 3))
    T_coarse = np.eye(4)
    T_coarse[:3, :3] = Rc @ rotation_about([0, 0, 1], np.radians(y0))
    T_coarse[:3, 3] = origin
    # Fine yaw: line fits to the edges' outermost points.
    yaw = y0
    converged = False
    it = 0
    n_edges = 0
    last = 0.0
    for it in range(1, min(cfg.max_iterations, 8) + 1):
        angles, weights = _edge_angles(edge, model.outline, yaw)
        n_edges = len(angles)
        if n_edges < 2:
            break
        delta = -float(np.average(angles, weights=weights))
        if it > 1 and delta * last < 0 and abs(delta) < 0.05:
            yaw += 0.5 * delta  # the edge points' re-binning makes it flip by ~0.01 degrees: split
            converged = True
            break
        yaw += delta
        last = delta
        if abs(delta) < 0.005:
            converged = True
            break
    diag.metric(outline_edges=n_edges)
    if n_edges < 2:
        diag.fail(f"plate outline: only {n_edges} of the plate's edges found (need 2)")
        return None
    T = np.eye(4)
    T[:3, :3] = Rc @ rotation_about([0, 0, 1], np.radians(yaw))
    T[:3, 3] = origin
    return T, T_coarse, it, converged


def _check_fit(src: Points, T_scan_template: Transform, pts: Points, dist: float) -> tuple[float, float]:
    """Fitness and inlier RMSE of template points ``pts`` at ``T_scan_template`` against the scan
    points ``src``: nearest scan point within ``dist`` (mm)."""
    if len(pts) == 0:
        return 0.0, float("inf")
    lo = pts.min(axis=0) - dist
    hi = pts.max(axis=0) + dist
    R, t = _frame(T_scan_template)
    # Every other scan point is enough: the template is sparser (1.5 mm voxels) than the scan.
    tgt = kernels.to_frame_in_box(src, R, t, lo, hi, 2 if len(src) > 100_000 else 1)
    if len(tgt) == 0:
        return 0.0, float("inf")
    d, _ = kernels.nearest_within(np.ascontiguousarray(pts), tgt, max(dist, 1e-6), dist)
    inl = np.isfinite(d)
    rmse = float(np.sqrt(np.mean(d[inl] ** 2))) if inl.any() else float("inf")
    return float(inl.mean()), rmse


# ----------------------------------------------------------------------------------------------
# 'icp' steps


def _bolt_top_seed(
    scan_t: Points, template_pts: Points, bolt_top_box: tuple[np.ndarray, np.ndarray] | None, search_mm: float
) -> np.ndarray | None:
    """Translation (template frame) that puts the template's bolt top on the scan's highest blob."""
    if bolt_top_box is None or len(scan_t) < 10:
        return None
    lo, hi = bolt_top_box
    in_tpl = np.all((template_pts >= lo) & (template_pts <= hi), axis=1)
    if in_tpl.sum() < 10:
        return None
    tpl_top = template_pts[in_tpl]
    tpl_xy = 0.5 * (tpl_top[:, :2].min(axis=0) + tpl_top[:, :2].max(axis=0))
    tpl_z = float(np.median(tpl_top[:, 2]))
    radius = 0.5 * float(np.max(hi[:2] - lo[:2]))
    near = np.all(np.abs(scan_t[:, :2] - tpl_xy) <= radius + search_mm, axis=1)
    cand = scan_t[near]
    if len(cand) < 10:
        return None
    z_top = float(np.percentile(cand[:, 2], 99.5))
    top = cand[cand[:, 2] > z_top - 1.5]
    if len(top) < 10:
        return None
    xy = 0.5 * (np.percentile(top[:, :2], 2, axis=0) + np.percentile(top[:, :2], 98, axis=0))
    return np.array([xy[0] - tpl_xy[0], xy[1] - tpl_xy[1], float(np.median(top[:, 2])) - tpl_z])


def _register_icp(src: Points, T_nom: Transform, model: RegistrationModel, cfg: RegistrationConfig,
                  diag: DiagnosticsBuilder) -> tuple[Transform, Transform, int, bool] | None:
    tpl = model.icp_points
    margin = cfg.coarse_translation_range_mm + 4 * cfg.max_correspondence_mm
    lo = tpl.min(axis=0) - margin
    hi = tpl.max(axis=0) + margin
    q = kernels.to_frame_in_box(src, *_frame(T_nom), lo, hi, 1)
    tpl_fine = tpl[stride_subsample(len(tpl), cfg.template_points)]
    tpl_coarse = tpl[stride_subsample(len(tpl), max(100, cfg.template_points // 5))]
    scan_t, _ = voxel_downsample(q, cfg.scan_voxel_mm)
    if len(scan_t) < 50:
        diag.fail(f"only {len(scan_t)} scan points near the expected fastener position")
        return None
    tree = cKDTree(scan_t)
    offset = _bolt_top_seed(scan_t, tpl, model.bolt_top_box, cfg.coarse_translation_range_mm)
    if offset is None or np.any(np.abs(offset[:2]) > cfg.coarse_translation_range_mm + 5):
        if offset is not None:
            diag.warn(f"bolt top found {np.linalg.norm(offset[:2]):.1f} mm off the nominal position; ignored it")
        offset = np.zeros(3)
    T_seed = np.eye(4)
    T_seed[:3, 3] = offset
    axis_xy = np.array([offset[0], offset[1], 0.0])
    n_steps = int(round(cfg.coarse_yaw_range_deg / cfg.icp_seed_step_deg))
    yaws = [0.0] + [s * i * cfg.icp_seed_step_deg for i in range(1, n_steps + 1) for s in (1, -1)]
    d_coarse = 4 * cfg.max_correspondence_mm
    best: tuple[float, IcpResult] | None = None
    for yaw in yaws:
        T0 = yaw_about_z(yaw, axis_xy) @ T_seed
        res = icp_point_to_point(tpl_coarse, tree, T0, max_correspondence=d_coarse, max_iterations=12,
                                 target_points=scan_t)
        score = res.fitness - 0.02 * res.rmse / d_coarse
        if best is None or score > best[0]:
            best = (score, res)
    assert best is not None
    T_coarse = best[1].T_target_source
    T = T_coarse
    iterations = 0
    converged = False
    for factor in (2.0, 1.0):
        res = icp_point_to_point(tpl_fine, tree, T, max_correspondence=factor * cfg.max_correspondence_mm,
                                 max_iterations=cfg.max_iterations, target_points=scan_t)
        T = res.T_target_source
        iterations += res.iterations
        converged = res.converged
    return T, T_coarse, iterations, converged


# ----------------------------------------------------------------------------------------------
# The stage


def register(
    scan_points: Points,
    model: RegistrationModel | Points,
    T_scan_template_nominal: Transform,
    cfg: RegistrationConfig,
    *,
    bolt_top_box: tuple[npt.ArrayLike, npt.ArrayLike] | None = None,
) -> RegistrationResult:
    """Register the template onto the (preprocessed) scan.

    Args:
        scan_points: (N, 3) scan frame, mm (the preprocess stage's points, or a thinned subset).
        model: ``prepare_model(...)`` of the template; a bare (M, 3) template-frame array runs
            the 'icp' method on it.
        T_scan_template_nominal: expected pose.
        bolt_top_box: with a bare array: the template-frame box around the bolt's upper
            surface, for the 'icp' translation seed.
    """
    diag = DiagnosticsBuilder("registration")
    T_nom = np.asarray(T_scan_template_nominal, dtype=np.float64)
    if not isinstance(model, RegistrationModel):
        pts = np.asarray(model, dtype=np.float64)
        model = RegistrationModel(fit_points=pts[stride_subsample(len(pts), cfg.template_points)], icp_points=pts,
                                  bolt_top_box=None if bolt_top_box is None else
                                  (np.asarray(bolt_top_box[0], float), np.asarray(bolt_top_box[1], float)))
    method = cfg.method
    if method == "features" and not model.has_features:
        diag.warn("the template has no axis and plane parts for the 'features' method; used 'icp'")
        method = "icp"

    src = np.ascontiguousarray(scan_points[stride_subsample(len(scan_points), cfg.scan_points)], dtype=np.float64)
    n_scan = len(src)
    diag.metric(method=method, n_scan_points=n_scan)
    fit_pts = model.fit_points
    if n_scan < 200:
        diag.fail(f"only {n_scan} scan points")
        return _failed(T_nom, fit_pts, n_scan, diag, method)

    run = _register_features if method == "features" else _register_icp
    out = run(src, T_nom, model, cfg, diag)
    if out is None:
        return _failed(T_nom, fit_pts, n_scan, diag, method)
    T_nt, T_nt_coarse, iterations, converged = out
    fitness, rmse = _check_fit(src, T_nom @ T_nt, fit_pts, cfg.max_correspondence_mm)

    T_scan_template = T_nom @ T_nt
    T_coarse = T_nom @ T_nt_coarse
    corr_deg = rotation_angle_deg(T_nt[:3, :3])
    corr_mm = float(np.linalg.norm(T_nt[:3, 3]))
    yaw = float(np.degrees(np.arctan2(T_nt[1, 0], T_nt[0, 0])))
    coarse_yaw = float(np.degrees(np.arctan2(T_nt_coarse[1, 0], T_nt_coarse[0, 0])))
    tilt = float(np.degrees(np.arccos(np.clip(T_nt[2, 2], -1.0, 1.0))))
    diag.metric(fitness=fitness, rmse_mm=rmse, iterations=iterations, converged=converged, yaw_deg=yaw,
                tilt_deg=tilt, coarse_yaw_deg=coarse_yaw, correction_deg=corr_deg, correction_mm=corr_mm)
    xy_off = float(np.linalg.norm(T_nt[:2, 3]))
    if fitness < cfg.min_fitness:
        diag.fail(
            f"fitness {fitness:.2f} < {cfg.min_fitness:.2f}: the template did not find the plate and block "
            "(fastener out of view, wrong template, or pose beyond the coarse search)"
        )
    elif rmse > cfg.max_rmse_mm:
        diag.fail(f"inlier RMSE {rmse:.2f} mm > {cfg.max_rmse_mm:.2f} mm")
    elif tilt > cfg.max_tilt_deg:
        diag.fail(f"the result is tilted {tilt:.1f} degrees from the nominal pose (> {cfg.max_tilt_deg:g})")
    elif xy_off > cfg.coarse_translation_range_mm + 10.0 or abs(yaw) > cfg.coarse_yaw_range_deg + 5.0:
        diag.fail(f"the result is {xy_off:.1f} mm and {yaw:.1f} degrees off nominal, beyond the search range")
    else:
        if not converged:
            diag.warn(f"the fine fit stopped after {iterations} iterations before converging")
        if fitness < min(0.95, cfg.min_fitness + 0.2):
            diag.warn(f"low fitness {fitness:.2f}: parts of the template found no scan points")
    return RegistrationResult(
        T_scan_template=T_scan_template,
        converged=converged,
        iterations=iterations,
        rmse=rmse,
        fitness=fitness,
        coarse_yaw_deg=coarse_yaw,
        coarse_offset_mm=T_nt_coarse[:3, 3].copy(),
        correction_from_nominal_deg=corr_deg,
        correction_from_nominal_mm=corr_mm,
        aligned=transform_points(T_scan_template, fit_pts),
        n_scan_points=n_scan,
        diagnostics=diag.build(),
        T_coarse=T_coarse,
        method=method,
        yaw_deg=yaw,
        tilt_deg=tilt,
    )


def _failed(T: Transform, tpl: Points, n_scan: int, diag: DiagnosticsBuilder, method: str) -> RegistrationResult:
    return RegistrationResult(
        T_scan_template=T, converged=False, iterations=0, rmse=float("inf"), fitness=0.0,
        coarse_yaw_deg=0.0, coarse_offset_mm=np.zeros(3), correction_from_nominal_deg=0.0,
        correction_from_nominal_mm=0.0, aligned=transform_points(T, tpl), n_scan_points=n_scan,
        diagnostics=diag.build(), T_coarse=None, method=method,
    )
