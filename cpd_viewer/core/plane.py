"""Stage 6, MSAC plane of the bolt's upper surface.

MSAC (Torr & Zisserman) scores a hypothesis by sum(min(r^2, t^2)) instead of RANSAC's inlier
count, so among planes with equal support the tighter one wins. The best hypothesis is refined
by a least-squares fit (SVD) to its inliers. The normal is oriented towards ``up`` (the
template's +z in the scan frame: towards the camera). Deterministic: a seeded sampler.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cpd_viewer.config import PlaneConfig
from cpd_viewer.core import kernels
from cpd_viewer.core.diagnostics import Diagnostics, DiagnosticsBuilder
from cpd_viewer.types import Points


@dataclass(frozen=True)
class PlaneResult:
    normal: npt.NDArray[np.float64]
    """(3,) unit normal (scan frame), pointing ``up`` (out of the bolt, towards the camera)."""
    offset: float
    """Plane: ``normal . x + offset = 0`` (mm)."""
    centroid: npt.NDArray[np.float64]
    """(3,) mean of the inliers, scan frame (a point on the plane)."""
    inliers: npt.NDArray[np.int64]
    """Indices of the inlier points."""
    rms_mm: float
    """RMS inlier distance to the refined plane (mm)."""
    n_points: int
    tilt_deg: float
    """Angle between the normal and ``up`` (degrees)."""
    diagnostics: Diagnostics

    def signed_distance(self, p: Points) -> npt.NDArray[np.float64]:
        """(N,) signed distances (mm), positive on the ``up`` side."""
        return p @ self.normal + self.offset

    def project(self, p: Points) -> Points:
        """(N, 3) orthogonal projections onto the plane (the paper's eq. 7)."""
        return p - self.signed_distance(p)[:, None] * self.normal


def _fit_lsq(p: Points) -> tuple[np.ndarray, float, np.ndarray]:
    c = p.mean(axis=0)
    _, _, vt = np.linalg.svd(p - c, full_matrices=False)
    n = vt[2]
    return n, float(-n @ c), c


def sample_triples(n: int, count: int, seed: int) -> npt.NDArray[np.int64]:
    """(count, 3) random index triples with 3 distinct entries each, deterministic in ``seed``."""
    rng = np.random.default_rng(seed)
    tri = rng.integers(0, n, size=(count, 3))
    for _ in range(100):
        bad = (tri[:, 0] == tri[:, 1]) | (tri[:, 0] == tri[:, 2]) | (tri[:, 1] == tri[:, 2])
        if not bad.any():
            break
        tri[bad] = rng.integers(0, n, size=(int(bad.sum()), 3))
    return tri


def msac_reference(points: Points, tri: npt.NDArray[np.int64], t2: float) -> tuple[np.ndarray, float, float]:
    """numpy reference of ``kernels.msac_best``: (normal, d, cost) of the best hypothesis."""
    a, b, c = points[tri[:, 0]], points[tri[:, 1]], points[tri[:, 2]]
    nrm = np.cross(b - a, c - a)
    ln = np.linalg.norm(nrm, axis=1)
    ok = ln > 1e-9
    nrm = nrm[ok] / ln[ok, None]
    d = -np.einsum("ij,ij->i", nrm, a[ok])
    cost = np.minimum((points @ nrm.T + d) ** 2, t2).sum(axis=0)
    j = int(np.argmin(cost))
    return nrm[j], float(d[j]), float(cost[j])


def fit_plane_msac(
    points: Points, cfg: PlaneConfig, *, up: npt.ArrayLike = (0.0, 0.0, -1.0), max_points: int = 5000
) -> PlaneResult:
    """Fit the dominant plane of ``points`` with MSAC and a least-squares refinement.

    Args:
        points: (N, 3) candidate points (scan frame, mm).
        up: direction the normal should point to (scan frame); default: towards a camera above.
        max_points: points beyond this are thinned deterministically before hypothesis scoring.
    """
    diag = DiagnosticsBuilder("plane")
    up_v = np.asarray(up, dtype=np.float64)
    up_v = up_v / np.linalg.norm(up_v)
    n_pts = len(points)
    if n_pts < max(3, cfg.min_inliers):
        diag.fail(f"only {n_pts} points on the bolt's upper surface (need {max(3, cfg.min_inliers)})")
        return PlaneResult(up_v, 0.0, np.zeros(3), np.zeros(0, np.int64), float("inf"), n_pts, 0.0, diag.build())
    sub = points if n_pts <= max_points else points[np.linspace(0, n_pts - 1, max_points).astype(np.int64)]
    tri = sample_triples(len(sub), cfg.iterations, cfg.seed)
    best_n, best_d, best_cost = kernels.msac_best(np.ascontiguousarray(sub, dtype=np.float64), tri, cfg.threshold_mm**2)
    if not np.isfinite(best_cost):  # every hypothesis degenerate (collinear points)
        best_n, best_d = up_v, 0.0
    inl = np.flatnonzero(np.abs(points @ best_n + best_d) < cfg.threshold_mm)
    if len(inl) >= 3:
        # Two refinement rounds: least squares on inliers, re-select inliers.
        for _ in range(2):
            best_n, best_d, _ = _fit_lsq(points[inl])
            new = np.flatnonzero(np.abs(points @ best_n + best_d) < cfg.threshold_mm)
            if len(new) < 3:
                break
            inl = new
    if best_n @ up_v < 0:
        best_n, best_d = -best_n, -best_d
    centroid = points[inl].mean(axis=0) if len(inl) else points.mean(axis=0)
    resid = points[inl] @ best_n + best_d
    rms = float(np.sqrt(np.mean(resid**2))) if len(inl) else float("inf")
    tilt = float(np.degrees(np.arccos(np.clip(best_n @ up_v, -1, 1))))
    frac = len(inl) / n_pts
    diag.metric(n_points=n_pts, n_inliers=len(inl), inlier_fraction=frac, rms_mm=rms, tilt_deg=tilt)
    if len(inl) < cfg.min_inliers:
        diag.fail(f"only {len(inl)} inliers within {cfg.threshold_mm} mm (need {cfg.min_inliers})")
    else:
        if frac < 0.5:
            diag.warn(f"only {frac:.0%} of bolt-top points are plane inliers")
        if tilt > 10:
            diag.warn(f"bolt-top plane tilted {tilt:.1f} deg from the template's axis")
    return PlaneResult(best_n, best_d, centroid, inl.astype(np.int64), rms, n_pts, tilt, diag.build())
