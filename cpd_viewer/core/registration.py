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
from scipy.spatial import ConvexHull, cKDTree

from cpd_viewer.config import RegistrationConfig
from cpd_viewer.core import kernels
from cpd_viewer.core.diagnostics import Diagnostics, DiagnosticsBuilder
from cpd_viewer.core.geometry import (
    rotation_angle_deg,
    stride_subsample,
    voxel_downsample,
    yaw_about_z,
)
from cpd_viewer.core.icp import IcpResult as IcpResult
from cpd_viewer.core.icp import icp_multiscale as icp_multiscale
from cpd_viewer.core.icp import icp_point_to_point as icp_point_to_point
from cpd_viewer.core.registration_features import _frame, register_features
from cpd_viewer.types import Points, Transform, transform_points

# ----------------------------------------------------------------------------------------------
# Point-to-point ICP (the 'icp' method, and a public building block)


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
# The fit check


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


def _register_icp(
    src: Points, T_nom: Transform, model: RegistrationModel, cfg: RegistrationConfig, diag: DiagnosticsBuilder
) -> tuple[Transform, Transform, int, bool] | None:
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
        res = icp_point_to_point(
            tpl_coarse, tree, T0, max_correspondence=d_coarse, max_iterations=12, target_points=scan_t
        )
        score = res.fitness - 0.02 * res.rmse / d_coarse
        if best is None or score > best[0]:
            best = (score, res)
    assert best is not None
    T_coarse = best[1].T_target_source
    T = T_coarse
    iterations = 0
    converged = False
    for factor in (2.0, 1.0):
        res = icp_point_to_point(
            tpl_fine,
            tree,
            T,
            max_correspondence=factor * cfg.max_correspondence_mm,
            max_iterations=cfg.max_iterations,
            target_points=scan_t,
        )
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
        model = RegistrationModel(
            fit_points=pts[stride_subsample(len(pts), cfg.template_points)],
            icp_points=pts,
            bolt_top_box=None
            if bolt_top_box is None
            else (np.asarray(bolt_top_box[0], float), np.asarray(bolt_top_box[1], float)),
        )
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

    run = register_features if method == "features" else _register_icp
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
    diag.metric(
        fitness=fitness,
        rmse_mm=rmse,
        iterations=iterations,
        converged=converged,
        yaw_deg=yaw,
        tilt_deg=tilt,
        coarse_yaw_deg=coarse_yaw,
        correction_deg=corr_deg,
        correction_mm=corr_mm,
    )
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
        T_scan_template=T,
        converged=False,
        iterations=0,
        rmse=float("inf"),
        fitness=0.0,
        coarse_yaw_deg=0.0,
        coarse_offset_mm=np.zeros(3),
        correction_from_nominal_deg=0.0,
        correction_from_nominal_mm=0.0,
        aligned=transform_points(T, tpl),
        n_scan_points=n_scan,
        diagnostics=diag.build(),
        T_coarse=None,
        method=method,
    )
