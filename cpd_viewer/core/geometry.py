"""Small geometric kernels shared by the stages (numpy, numba kernels from ``kernels``)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from cpd_viewer.core import kernels
from cpd_viewer.types import Points, Transform


def bounds(points: Points) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Per-axis minimum and maximum of (N, 3) points (N >= 1): ``points.min(axis=0)`` and
    ``.max(axis=0)``, the same values from per-column reductions (~10x faster on (N, 3))."""
    return (
        np.array([points[:, a].min() for a in range(3)]),
        np.array([points[:, a].max() for a in range(3)]),
    )


def voxel_keys(points: Points, voxel_mm: float) -> npt.NDArray[np.int64]:
    """(N,) int64 key of the voxel each point falls in (unique per voxel within this array)."""
    q = np.floor(points / voxel_mm).astype(np.int64)
    q -= q.min(axis=0)
    span = q.max(axis=0) + 1
    return (q[:, 0] * span[1] + q[:, 1]) * span[2] + q[:, 2]


def voxel_downsample(points: Points, voxel_mm: float) -> tuple[Points, npt.NDArray[np.int64]]:
    """Centroid of the points in each voxel (numba hashing, one pass).

    Returns:
        (M, 3) centroids, voxels in the order their first point appears (deterministic), and
        the (N,) voxel index of each input point.
    """
    if len(points) == 0 or voxel_mm <= 0:
        return points.copy(), np.arange(len(points))
    return kernels.voxel_centroids(np.ascontiguousarray(points, dtype=np.float64), float(voxel_mm))


def voxel_downsample_reference(points: Points, voxel_mm: float) -> tuple[Points, npt.NDArray[np.int64]]:
    """numpy reference of ``voxel_downsample`` (voxels ordered by key instead): the test oracle."""
    if len(points) == 0 or voxel_mm <= 0:
        return points.copy(), np.arange(len(points))
    _, inverse, counts = np.unique(voxel_keys(points, voxel_mm), return_inverse=True, return_counts=True)
    out = np.empty((len(counts), 3))
    for d in range(3):
        out[:, d] = np.bincount(inverse, weights=points[:, d], minlength=len(counts))
    out /= counts[:, None]
    return out, inverse


def voxel_occupancy(points: Points, voxel_mm: float) -> npt.NDArray[np.int64]:
    """(N,) number of points sharing each point's voxel (numba hashing)."""
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    return kernels.voxel_counts(np.ascontiguousarray(points, dtype=np.float64), float(voxel_mm))


def voxel_occupancy_reference(points: Points, voxel_mm: float) -> npt.NDArray[np.int64]:
    """numpy reference of ``voxel_occupancy``."""
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    _, inverse, counts = np.unique(voxel_keys(points, voxel_mm), return_inverse=True, return_counts=True)
    return counts[inverse]


def _knn_cell(p: npt.NDArray[np.float64], k: int, factor: float) -> float:
    """The grid cell of the kNN searches: ``factor`` x the typical k-th neighbour distance (from a
    sample), and no more than ~8 M cells over the cloud's bounding box."""
    n = len(p)
    lo, hi = bounds(p)
    span = hi - lo
    ext = float(np.max(span)) if n > 1 else 1.0
    h0 = max(ext / 64.0, 1e-9)
    r_k = float(kernels.kth_distance_sample(p, k, 64, h0)) if n > 64 else ext
    return max(factor * r_k, 1e-9, float(np.cbrt(np.prod(span + 1e-9) / 8e6)))


def knn(points: Points, k: int) -> npt.NDArray[np.int32]:
    """(N, k) indices of each point's k nearest neighbours sorted by distance (itself first unless
    duplicated): exact, a numba uniform-grid search (2x faster than ``cKDTree`` at k = 32)."""
    n = len(points)
    k_eff = min(k, n)
    if k_eff == 0:
        return np.zeros((n, 0), np.int32)
    p = np.ascontiguousarray(points, dtype=np.float64)
    return kernels.knn_grid(p, k_eff, _knn_cell(p, k_eff, 1.2))


def knn_at(points: Points, query_index: npt.NDArray[np.int64], k: int) -> npt.NDArray[np.int64]:
    """(M, k) indices of the k nearest neighbours of ``points[query_index]`` among ``points``,
    sorted by distance (the query itself first unless duplicated): exact, what
    ``cKDTree(points).query(points[query_index], k)`` gives, a numba grid search with the cell
    at about the k-th neighbour distance (~2x faster than building and querying the tree for a
    few hundred queries at k = 150). ``k <= len(points)``."""
    n = len(points)
    if not 0 < k <= n:
        raise ValueError(f"knn_at needs 0 < k <= {n} points, got k={k}")
    p = np.ascontiguousarray(points, dtype=np.float64)
    return kernels.knn_at(p, np.ascontiguousarray(query_index, dtype=np.int64), k, _knn_cell(p, k, 1.0))


def knn_reference(points: Points, k: int) -> npt.NDArray[np.int32]:
    """``cKDTree`` reference of ``knn``."""
    from scipy.spatial import cKDTree

    k_eff = min(k, len(points))
    _, idx = cKDTree(points).query(points, k=k_eff)
    return np.asarray(idx, dtype=np.int32).reshape(len(points), k_eff)


def to_frame(T_a_b: Transform, p_a: Points) -> Points:
    """Express frame-a points in frame b: ``p_b = T_a_b^-1 p_a``."""
    return (p_a - T_a_b[:3, 3]) @ T_a_b[:3, :3]


def stride_subsample(n: int, max_points: int) -> npt.NDArray[np.int64] | slice:
    """A deterministic, spatially even selector of at most ~``max_points`` of ``n`` points."""
    if n <= max_points:
        return slice(None)
    step = int(np.ceil(n / max_points))
    return slice(0, n, step)


def kabsch(src: Points, dst: Points, weights: npt.NDArray[np.float64] | None = None) -> Transform:
    """Least-squares rigid transform ``T_dst_src`` mapping ``src`` onto ``dst`` (Umeyama, no scale)."""
    if weights is None:
        cs, cd = src.mean(axis=0), dst.mean(axis=0)
        H = (src - cs).T @ (dst - cd)
    else:
        w = weights / weights.sum()
        cs, cd = w @ src, w @ dst
        H = ((src - cs) * w[:, None]).T @ (dst - cd)
    U, _, Vt = np.linalg.svd(H)
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cd - R @ cs
    return T


def rotation_angle_deg(R: npt.NDArray[np.float64]) -> float:
    """Angle (degrees) of a 3x3 rotation."""
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def yaw_about_z(angle_deg: float, center: npt.ArrayLike = (0.0, 0.0, 0.0)) -> Transform:
    """Rotation about the z axis through ``center`` (a point in the same frame)."""
    a = np.radians(angle_deg)
    c, s = np.cos(a), np.sin(a)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    ctr = np.asarray(center, dtype=np.float64)
    T[:3, 3] = ctr - T[:3, :3] @ ctr
    return T
