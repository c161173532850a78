"""Stage 2, registration: place the bolt template on the scan.

Coarse: the bolt head is the highest compact part of a fastener (the paper's observation), so
its top gives the translation; a grid of yaw seeds (+-``coarse_yaw_range_deg``) each run a short
ICP and the best-scoring seed wins. Fine: point-to-point ICP, coarse to fine correspondence
distances (4x, 2x, 1x ``max_correspondence_mm``). Point-to-plane ICP slides sideways on this
top-down geometry (../shared/notes/performance.md), point-to-point does not.

``T_scan_template`` maps template-frame points into the scan: ``p_scan = T_scan_template @ p``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from cpd_viewer.config import RegistrationConfig
from cpd_viewer.core.diagnostics import Diagnostics, DiagnosticsBuilder
from cpd_viewer.core.geometry import (
    kabsch,
    rotation_angle_deg,
    stride_subsample,
    to_frame,
    voxel_downsample,
    yaw_about_z,
)
from cpd_viewer.types import Points, Transform, transform_points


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


@dataclass(frozen=True)
class RegistrationResult:
    T_scan_template: Transform
    """Template frame -> scan frame."""
    converged: bool
    iterations: int
    """Fine-ICP iterations (all stages)."""
    rmse: float
    """Inlier RMS distance at ``max_correspondence_mm`` (mm)."""
    fitness: float
    """Inlier fraction of template points at ``max_correspondence_mm``."""
    coarse_yaw_deg: float
    """Yaw offset (about the template z axis) of the winning coarse seed."""
    coarse_offset_mm: npt.NDArray[np.float64]
    """Translation the bolt-top detection moved the seed by (template frame, mm)."""
    correction_from_nominal_deg: float
    """Rotation between the nominal pose and the result (degrees)."""
    correction_from_nominal_mm: float
    """Distance between the nominal and registered template origins (mm)."""
    aligned: Points
    """The template points used, moved by ``T_scan_template`` (scan frame) for drawing."""
    n_scan_points: int
    """Scan points ICP matched against (after thinning)."""
    diagnostics: Diagnostics

    @property
    def ok(self) -> bool:
        return self.diagnostics.ok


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


def register(
    scan_points: Points,
    template_points: Points,
    T_scan_template_nominal: Transform,
    cfg: RegistrationConfig,
    *,
    bolt_top_box: tuple[npt.ArrayLike, npt.ArrayLike] | None = None,
) -> RegistrationResult:
    """Coarse-to-fine registration of the template onto the (preprocessed) scan.

    Args:
        scan_points: (N, 3) scan frame, mm (the preprocess stage's output).
        template_points: (M, 3) template frame, mm (the registration parts).
        T_scan_template_nominal: expected pose.
        bolt_top_box: template-frame box around the bolt's upper surface, for the coarse seed.
    """
    diag = DiagnosticsBuilder("registration")
    T_nom = np.asarray(T_scan_template_nominal, dtype=np.float64)
    box = None if bolt_top_box is None else (np.asarray(bolt_top_box[0], float), np.asarray(bolt_top_box[1], float))

    # Template subsets: deterministic, spread over the parts.
    tpl_fine = template_points[stride_subsample(len(template_points), cfg.template_points)]
    tpl_coarse = template_points[stride_subsample(len(template_points), max(100, cfg.template_points // 5))]

    # Scan points near the template (in the nominal frame), thinned.
    margin = cfg.coarse_translation_range_mm + 4 * cfg.max_correspondence_mm
    lo = template_points.min(axis=0) - margin
    hi = template_points.max(axis=0) + margin
    scan_t = to_frame(T_nom, scan_points[stride_subsample(len(scan_points), 120_000)])
    scan_t = scan_t[np.all((scan_t >= lo) & (scan_t <= hi), axis=1)]
    scan_t, _ = voxel_downsample(scan_t, cfg.scan_voxel_mm)
    n_scan = len(scan_t)
    if n_scan < 50:
        diag.fail(f"only {n_scan} scan points near the expected fastener position")
        return _failed(T_nom, tpl_fine, n_scan, diag)
    tree = cKDTree(scan_t)  # ICP runs in the nominal template frame: T below is T_nominal_template

    # Coarse: bolt-top translation seed, then a yaw grid about the bolt axis.
    offset = _bolt_top_seed(scan_t, template_points, box, cfg.coarse_translation_range_mm)
    if offset is None or np.any(np.abs(offset[:2]) > cfg.coarse_translation_range_mm + 5):
        if offset is not None:
            diag.warn(f"bolt top found {np.linalg.norm(offset[:2]):.1f} mm off the nominal position; ignored it")
        offset = np.zeros(3)
    T_seed = np.eye(4)
    T_seed[:3, 3] = offset
    axis_xy = np.array([offset[0], offset[1], 0.0])
    n_steps = int(round(cfg.coarse_yaw_range_deg / cfg.coarse_yaw_step_deg))
    yaws = [0.0] + [s * i * cfg.coarse_yaw_step_deg for i in range(1, n_steps + 1) for s in (1, -1)]
    d_coarse = 4 * cfg.max_correspondence_mm
    best: tuple[float, float, float, IcpResult] | None = None
    for yaw in yaws:
        T0 = yaw_about_z(yaw, axis_xy) @ T_seed
        res = icp_point_to_point(tpl_coarse, tree, T0, max_correspondence=d_coarse, max_iterations=12, target_points=scan_t)
        score = res.fitness - 0.02 * res.rmse / d_coarse
        if best is None or score > best[0]:
            best = (score, yaw, res.fitness, res)
    assert best is not None
    _, yaw_best, _, coarse = best

    # Fine: 2x then 1x the correspondence distance on the larger template subset.
    T = coarse.T_target_source
    iterations = 0
    converged = False
    for factor in (2.0, 1.0):
        res = icp_point_to_point(
            tpl_fine, tree, T, max_correspondence=factor * cfg.max_correspondence_mm,
            max_iterations=cfg.max_iterations, target_points=scan_t,
        )
        T = res.T_target_source
        iterations += res.iterations
        converged = res.converged
    T_scan_template = T_nom @ T
    dR = T_scan_template[:3, :3] @ T_nom[:3, :3].T
    corr_deg = rotation_angle_deg(dR)
    corr_mm = float(np.linalg.norm(T_scan_template[:3, 3] - T_nom[:3, 3]))
    diag.metric(
        fitness=res.fitness, rmse_mm=res.rmse, iterations=iterations, converged=converged,
        coarse_yaw_deg=yaw_best, correction_deg=corr_deg, correction_mm=corr_mm, n_scan_points=n_scan,
    )
    if res.fitness < cfg.min_fitness:
        diag.fail(
            f"fitness {res.fitness:.2f} < {cfg.min_fitness:.2f}: the template did not find the bolt and plate "
            "(fastener out of view, wrong template, or pose beyond the coarse search)"
        )
    elif res.rmse > cfg.max_rmse_mm:
        diag.fail(f"inlier RMSE {res.rmse:.2f} mm > {cfg.max_rmse_mm:.2f} mm")
    else:
        if not converged:
            diag.warn(f"ICP stopped at the iteration limit ({cfg.max_iterations}) before converging")
        if res.fitness < min(0.95, cfg.min_fitness + 0.2):
            diag.warn(f"low fitness {res.fitness:.2f}: parts of the template found no scan points")
    return RegistrationResult(
        T_scan_template=T_scan_template,
        converged=converged,
        iterations=iterations,
        rmse=res.rmse,
        fitness=res.fitness,
        coarse_yaw_deg=float(yaw_best),
        coarse_offset_mm=offset,
        correction_from_nominal_deg=corr_deg,
        correction_from_nominal_mm=corr_mm,
        aligned=transform_points(T_scan_template, tpl_fine),
        n_scan_points=n_scan,
        diagnostics=diag.build(),
    )


def _failed(T: Transform, tpl: Points, n_scan: int, diag: DiagnosticsBuilder) -> RegistrationResult:
    return RegistrationResult(
        T_scan_template=T, converged=False, iterations=0, rmse=float("inf"), fitness=0.0,
        coarse_yaw_deg=0.0, coarse_offset_mm=np.zeros(3), correction_from_nominal_deg=0.0,
        correction_from_nominal_mm=0.0, aligned=transform_points(T, tpl), n_scan_points=n_scan,
        diagnostics=diag.build(),
    )
