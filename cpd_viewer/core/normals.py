"""Stage 4, kNN PCA normals of the rod points, oriented consistently outward.

For each point, the covariance of its k nearest neighbours (itself included) is decomposed;
the eigenvector of the smallest eigenvalue is the surface normal (the paper's eq. 4-5). Its
sign is ambiguous: ``orientation="camera"`` flips each normal to face the viewpoint (the camera
is above the fastener, so every visible rod normal faces it); ``"propagate"`` is the paper's
scheme: a seed facing the camera, then the sign is carried along a minimum spanning tree of the
kNN graph, flipping a normal whose inner product with its parent's is negative.

The neighbour lists of ``max(k, K_CACHE)`` neighbours are kept in the result, so a k slider
re-runs only the covariance and eigen solve (milliseconds); a batch worker keeps only k
(``keep_neighbours``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree

from cpd_viewer.config import NormalsConfig
from cpd_viewer.core import kernels
from cpd_viewer.core.diagnostics import Diagnostics, DiagnosticsBuilder
from cpd_viewer.core.geometry import knn as knn
from cpd_viewer.types import Points

K_CACHE = 32
"""Neighbours kept per point so that any k <= 32 re-runs without a new neighbour search."""

_KEEP = {"k": K_CACHE}


def keep_neighbours(k: int) -> int:
    """Set how many neighbours per point ``estimate_normals`` searches and keeps in this process
    (at least the config's k; ``K_CACHE`` by default, for the app's k slider). A batch worker,
    which never re-runs a scan with another k, sets 0: only k are searched (the first k columns
    of a longer search are the same lists, so every value is unchanged; ~25 % of the kNN time
    at k = 16). Returns the previous setting."""
    if k < 0:
        raise ValueError(f"keep_neighbours needs k >= 0, got {k}")
    prev, _KEEP["k"] = _KEEP["k"], int(k)
    return prev


@dataclass(frozen=True)
class NormalsResult:
    normals: Points
    """(N, 3) unit normals, oriented outward (towards the viewpoint for visible surfaces)."""
    raw_normals: Points
    """(N, 3) unit normals before orientation (PCA's arbitrary sign), for display."""
    eigenvalues: npt.NDArray[np.float64]
    """(N, 3) covariance eigenvalues, descending (mm^2)."""
    surface_variation: npt.NDArray[np.float64]
    """(N,) lambda_min / (lambda_1 + lambda_2 + lambda_3): 0 on a plane, 1/3 isotropic."""
    flipped_fraction: float
    """Fraction of raw normals whose sign orientation flipped."""
    consistency: float
    """Fraction of neighbour pairs whose oriented normals agree in sign (1 = consistent)."""
    neighbors: npt.NDArray[np.int32]
    """(N, K) neighbour indices sorted by distance (self first), K >= k: the k-slider cache."""
    k: int
    diagnostics: Diagnostics


def covariances(points: Points, neighbors: npt.NDArray[np.int32]) -> npt.NDArray[np.float64]:
    """(N, 6) neighbourhood covariances as (xx, yy, zz, xy, xz, yz), mm^2 (numpy reference of
    ``kernels.pca_normals``)."""
    c = points - points.mean(axis=0)
    nb = c[neighbors]  # (N, k, 3)
    mean = nb.mean(axis=1)
    d = nb - mean[:, None, :]
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    k = neighbors.shape[1]
    return (
        np.stack(
            [(x * x).sum(1), (y * y).sum(1), (z * z).sum(1), (x * y).sum(1), (x * z).sum(1), (y * z).sum(1)], axis=1
        )
        / k
    )


def smallest_eigvec_sym3(cov6: npt.NDArray[np.float64]) -> tuple[Points, npt.NDArray[np.float64]]:
    """Closed-form eigen-decomposition of many symmetric 3x3 matrices.

    Args:
        cov6: (N, 6) as (xx, yy, zz, xy, xz, yz).

    Returns:
        (N, 3) unit eigenvectors of the smallest eigenvalue and (N, 3) eigenvalues, descending.
    """
    a, b, c, d, e, f = (cov6[:, i] for i in range(6))  # [[a d e] [d b f] [e f c]]
    q = (a + b + c) / 3.0
    p1 = d * d + e * e + f * f
    p2 = (a - q) ** 2 + (b - q) ** 2 + (c - q) ** 2 + 2.0 * p1
    p = np.sqrt(p2 / 6.0)
    safe = p > 1e-300
    ps = np.where(safe, p, 1.0)
    ba, bb, bc = (a - q) / ps, (b - q) / ps, (c - q) / ps
    bd, be, bf = d / ps, e / ps, f / ps
    det = ba * (bb * bc - bf * bf) - bd * (bd * bc - bf * be) + be * (bd * bf - bb * be)
    r = np.clip(det / 2.0, -1.0, 1.0)
    phi = np.arccos(r) / 3.0
    l1 = q + 2.0 * p * np.cos(phi)
    l3 = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    l2 = 3.0 * q - l1 - l3
    l1, l2, l3 = np.where(safe, l1, q), np.where(safe, l2, q), np.where(safe, l3, q)
    # Eigenvector of l3: the largest cross product of two rows of (A - l3 I).
    r0 = np.stack([a - l3, d, e], axis=1)
    r1 = np.stack([d, b - l3, f], axis=1)
    r2 = np.stack([e, f, c - l3], axis=1)
    c01, c02, c12 = np.cross(r0, r1), np.cross(r0, r2), np.cross(r1, r2)
    n01, n02, n12 = (np.einsum("ij,ij->i", v, v) for v in (c01, c02, c12))
    best = np.where(n01 >= n02, np.where(n01 >= n12, 0, 2), np.where(n02 >= n12, 1, 2))
    vec = np.where((best == 0)[:, None], c01, np.where((best == 1)[:, None], c02, c12))
    norm = np.sqrt(np.maximum(np.einsum("ij,ij->i", vec, vec), 1e-300))
    vec = vec / norm[:, None]
    degenerate = ~safe | (norm < 1e-150)
    if degenerate.any():
        vec[degenerate] = (0.0, 0.0, 1.0)
    return vec, np.stack([l1, l2, l3], axis=1)


def _propagate_signs(
    normals: Points, neighbors: npt.NDArray[np.int32], facing: npt.NDArray[np.float64]
) -> npt.NDArray[np.bool_]:
    """Paper's orientation: per connected component, seed at the most camera-facing normal and
    carry the sign along a minimum spanning tree of the kNN graph (weights 1 - |n_i . n_j|)."""
    n, k = neighbors.shape
    rows = np.repeat(np.arange(n), k - 1)
    cols = neighbors[:, 1:].ravel()
    dots = np.einsum("ij,ij->i", normals[rows], normals[cols])
    w = 1.0 - np.abs(dots) + 1e-6
    g = coo_matrix((w, (rows, cols)), shape=(n, n)).tocsr()
    g = g.maximum(g.T)
    mst = minimum_spanning_tree(g)
    mst = mst + mst.T
    n_comp, labels = connected_components(mst, directed=False)
    flip = np.zeros(n, dtype=bool)
    for comp in range(n_comp):
        members = np.flatnonzero(labels == comp)
        seed = int(members[np.argmax(np.abs(facing[members]))])
        flip[seed] = facing[seed] < 0
        order, pred = breadth_first_order(mst, seed, directed=False, return_predecessors=True)
        order_l = order[1:].tolist()
        pred_l = pred[order[1:]].tolist()
        pair_dot = np.einsum("ij,ij->i", normals[order[1:]], normals[pred[order[1:]]]) < 0
        fl = flip.tolist()
        for node, parent, opposite in zip(order_l, pred_l, pair_dot.tolist(), strict=True):
            fl[node] = fl[parent] ^ opposite
        flip = np.asarray(fl, dtype=bool)
    return flip


def estimate_normals(
    points: Points, cfg: NormalsConfig, *, neighbors: npt.NDArray[np.int32] | None = None
) -> NormalsResult:
    """PCA normals with k neighbours, oriented per ``cfg.orientation``.

    Args:
        points: (N, 3) rod points, scan frame, mm.
        neighbors: a previous result's neighbour cache for the SAME points (reused when it has
            at least k columns).
    """
    diag = DiagnosticsBuilder("normals")
    n = len(points)
    k = cfg.k
    if n < k + 1:
        diag.fail(f"{n} points are too few for k={k} neighbours")
        empty = np.zeros((n, 3))
        return NormalsResult(
            empty, empty, np.zeros((n, 3)), np.zeros(n), 0.0, 0.0, np.zeros((n, 0), np.int32), k, diag.build()
        )
    if neighbors is None or neighbors.shape[0] != n or neighbors.shape[1] < k:
        neighbors = knn(points, max(k, _KEEP["k"]))
    nb = neighbors[:, :k]
    raw, eig = kernels.pca_normals(np.ascontiguousarray(points, dtype=np.float64), np.ascontiguousarray(neighbors), k)
    view = np.asarray(cfg.viewpoint, dtype=np.float64)
    if cfg.orientation == "camera":
        normals, flip = kernels.orient_to_viewpoint(raw, np.ascontiguousarray(points, dtype=np.float64), view)
        facing_fraction = 1.0  # by construction
    else:
        facing = np.einsum("ij,ij->i", raw, view - points)
        flip = _propagate_signs(raw, nb, facing)
        normals = np.where(flip[:, None], -raw, raw)
        facing_fraction = float((np.einsum("ij,ij->i", normals, view - points) > 0).mean())
    total = eig[:, 0] + eig[:, 1] + eig[:, 2]
    variation = eig[:, 2] / np.maximum(total, 1e-300)
    variation[total <= 0] = 1.0 / 3.0
    # Consistency over a deterministic sample of neighbour pairs.
    step = max(1, n // 5000)
    sample = np.arange(0, n, step)
    consistency = float(kernels.sign_consistency(normals, neighbors, k, step))
    # Distribution figures on the same sample (the full arrays are in the result).
    v_s = variation[sample]
    med_var, p95_var = (float(x) for x in np.percentile(v_s, [50, 95]))
    ratio = eig[sample, 1] / np.maximum(eig[sample, 0], 1e-300)
    diag.metric(
        k=k,
        n_points=n,
        median_surface_variation=med_var,
        p95_surface_variation=p95_var,
        flipped_fraction=float(flip.mean()),
        consistency=consistency,
        facing_camera=facing_fraction,
        median_eig_ratio_l2_l1=float(np.median(ratio)),
    )
    if med_var > 0.05:
        diag.warn(
            f"median surface variation {med_var:.3f} > 0.05: neighbourhoods are not surface-like (noise, k too small?)"
        )
    if consistency < 0.9:
        diag.warn(f"only {consistency:.0%} of neighbouring normals agree in sign after orientation")
    if facing_fraction < 0.9:
        diag.warn(f"only {facing_fraction:.0%} of oriented normals face the camera")
    return NormalsResult(normals, raw, eig, variation, float(flip.mean()), consistency, neighbors, k, diag.build())
