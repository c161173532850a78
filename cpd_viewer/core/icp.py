"""Point-to-point ICP (closest point, Kabsch): the 'icp' registration method's engine and a
public building block (the evaluation's ICP baselines use it too).

``T_target_source`` maps source points into the target frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from cpd_viewer.core.geometry import kabsch, rotation_angle_deg, voxel_downsample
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
    for it in range(1, max_iterations + 1):  # noqa: B007 - the count is read after the loop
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


__all__ = ["IcpResult", "icp_multiscale", "icp_point_to_point"]
