"""A clip's nominal centerline and bar radius: a tube fit to its mesh, and polyline ordering (no file I/O).

A spring clip is a bar of constant radius ``r`` bent along a smooth centerline. Every point
``p`` of its surface with outward normal ``n`` has its centerline point at ``p - r n``; at the
right ``r`` these points collapse onto a curve, at a wrong one they spread over a thin tube of
radius ``|r - r_true|``. :func:`fit_tube` finds ``r`` where the collapsed points are most
line-like (local PCA: the two smaller eigenvalues against the largest), keeps the line-like
ones (the end caps are not), and orders them into a polyline (:func:`order_polyline`).

:func:`order_polyline` turns unordered centerline points -- of a mesh, or the pipeline's
measured centerline of a reference scan, with gaps where the clip is hidden under the washer --
into one ordered, smoothed polyline: pieces (points linked within ``link_mm``), each ordered
along the longest path of its minimum spanning tree, then chained end to end where the ends
continue each other (distance weighted by how well the ends' tangents point at each other), so
a gap under the washer joins the leg to the arch that continues it, not to the other leg.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.optimize import minimize_scalar
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra, minimum_spanning_tree
from scipy.spatial import cKDTree

from cpd_viewer.core.geometry import voxel_downsample
from cpd_viewer.types import Points

LINE_RATIO_MAX = 0.05
"""A collapsed point is on the centerline when its neighbourhood's two smaller PCA eigenvalues
sum to less than this fraction of the largest (a line; an end cap's points form a disk)."""


@dataclass(frozen=True)
class TubeFit:
    """A tube fitted to surface points."""

    radius_mm: float
    centerline: Points
    """(M, 3) ordered polyline (same frame as the input), ``spacing_mm`` apart."""
    line_fraction: float
    """Fraction of the surface points whose centerline point is line-like (the tube wall)."""
    spread_mm: float
    """Median distance of the kept centerline points to the polyline (mm)."""
    pieces: int
    """Pieces the centerline points fell into before chaining (1 for a whole tube)."""


def _line_ratio(q: Points, k: int, sample: npt.NDArray[np.int64]) -> npt.NDArray[np.float64]:
    """(len(sample),) (l2 + l3) / l1 of the k-neighbourhood PCA of ``q[sample]`` in ``q``."""
    tree = cKDTree(q)
    _, nn = tree.query(q[sample], k=min(k, len(q)))
    nb = q[nn]
    c = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", c, c) / nb.shape[1]
    ev = np.linalg.eigvalsh(cov)  # ascending
    return (ev[:, 0] + ev[:, 1]) / np.maximum(ev[:, 2], 1e-18)


NEIGHBOUR_MM = 0.25
"""Radius of the neighbourhood the radius estimate counts collapsed points in (mm)."""


def tube_radius(
    points: Points, normals: npt.ArrayLike, *, r_min: float = 0.5, r_max: float = 60.0, n_sample: int = 4000
) -> float:
    """The radius at which ``points - r normals`` collapse onto a curve (mm): where the collapsed
    points have the most neighbours within ``NEIGHBOUR_MM`` (on a curve their density is highest;
    at a wrong radius they spread over a tube of radius ``|r - r_true|``).

    Args:
        points: (N, 3) surface points of a tube (mm). normals: (N, 3) their outward unit normals
            (smooth ones: ``surface_samples(..., smooth_normals=True)``).
        r_min, r_max: Search range (mm).
    """
    p = np.asarray(points, float)
    n = np.asarray(normals, float)
    rng = np.random.default_rng(0)
    sample = rng.choice(len(p), size=min(n_sample, len(p)), replace=False)

    def cost(r: float) -> float:
        q = p - r * n
        return -float(np.mean(cKDTree(q).query_ball_point(q[sample], NEIGHBOUR_MM, return_length=True)))

    grid = np.geomspace(r_min, r_max, 64)
    costs = [cost(r) for r in grid]
    i = int(np.argmin(costs))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    res = minimize_scalar(cost, bounds=(lo, hi), method="bounded", options={"xatol": 1e-3})
    return float(res.x)


def _path_of_piece(nodes: Points, link_mm: float) -> npt.NDArray[np.int64]:
    """Indices of ``nodes`` along the longest path of their minimum spanning tree (one piece)."""
    if len(nodes) < 3:
        return np.arange(len(nodes))
    pairs = cKDTree(nodes).query_pairs(link_mm, output_type="ndarray")
    w = np.linalg.norm(nodes[pairs[:, 0]] - nodes[pairs[:, 1]], axis=1) + 1e-9
    g = coo_matrix((w, (pairs[:, 0], pairs[:, 1])), shape=(len(nodes), len(nodes))).tocsr()
    mst = minimum_spanning_tree(g)
    mst = mst + mst.T
    d0 = dijkstra(mst, indices=0)
    a = int(np.argmax(np.where(np.isfinite(d0), d0, -1)))
    da, pred = dijkstra(mst, indices=a, return_predecessors=True)
    b = int(np.argmax(np.where(np.isfinite(da), da, -1)))
    path = [b]
    while path[-1] != a:
        path.append(int(pred[path[-1]]))
    return np.array(path[::-1], np.int64)


def _smooth(path: Points, window_mm: float) -> Points:
    """Moving average over +-``window_mm`` of arc length (ends: a shrinking symmetric window)."""
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))]
    out = np.empty_like(path)
    for i in range(len(path)):
        h = min(window_mm, s[i] - s[0], s[-1] - s[i])
        sel = np.abs(s - s[i]) <= h + 1e-12
        out[i] = path[sel].mean(axis=0)
    return out


def resample(polyline: Points, spacing_mm: float) -> Points:
    """Points every ``spacing_mm`` of arc length along ``polyline`` (both ends kept)."""
    p = np.asarray(polyline, float)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    keep = np.r_[True, seg > 1e-9]
    p = p[keep]
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]
    if s[-1] <= 0:
        return p[:1].copy()
    n = max(2, round(float(s[-1]) / spacing_mm) + 1)
    t = np.linspace(0.0, s[-1], n)
    return np.column_stack([np.interp(t, s, p[:, d]) for d in range(3)])


def _end_dir(piece: Points, at_end: bool, span_mm: float = 5.0) -> np.ndarray:
    """Outward unit tangent at one end of an ordered piece."""
    q = piece if at_end else piece[::-1]
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(q[::-1], axis=0), axis=1))]
    j = int(np.searchsorted(s, span_mm))
    ref = q[::-1][min(j, len(q) - 1)]
    d = q[-1] - ref
    nrm = float(np.linalg.norm(d))
    return d / nrm if nrm > 1e-9 else np.zeros(3)


def chain_pieces(pieces: list[Points]) -> tuple[Points, int]:
    """One polyline from ordered pieces, joined where their ends continue each other.

    Joining end A (position a, outward tangent ta) to end B (b, tb) costs
    ``|b - a| * (1 + 2 (1 - ta.u) + 2 (1 + tb.u))`` with ``u`` the unit vector a -> b: the
    distance when the tangents point at each other, five times it across. Cheapest joins first,
    no cycles, each end once; what is left unjoined is chained by distance.

    Returns:
        (the polyline, the number of joins made).
    """
    if len(pieces) == 1:
        return pieces[0], 0
    ends = []  # (piece, at_end, position, outward tangent)
    for i, pc in enumerate(pieces):
        ends.append((i, False, pc[0], _end_dir(pc, False)))
        ends.append((i, True, pc[-1], _end_dir(pc, True)))
    cand = []
    for x in range(len(ends)):
        for y in range(x + 1, len(ends)):
            i, _, a, ta = ends[x]
            j, _, b, tb = ends[y]
            if i == j:
                continue
            v = b - a
            L = float(np.linalg.norm(v))
            u = v / L if L > 1e-9 else np.zeros(3)
            cand.append((L * (1.0 + 2.0 * (1.0 - ta @ u) + 2.0 * (1.0 + tb @ u)), x, y))
    cand.sort()
    parent = list(range(len(pieces)))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    used: set[int] = set()
    link: dict[int, int] = {}
    joins = 0
    for _, x, y in cand:
        if x in used or y in used:
            continue
        i, j = ends[x][0], ends[y][0]
        if root(i) == root(j):
            continue
        parent[root(i)] = root(j)
        used |= {x, y}
        link[x], link[y] = y, x
        joins += 1
        if joins == len(pieces) - 1:
            break
    # walk from a free end: end index e = 2 * piece + (1 if at its last point)
    free = [e for e in range(len(ends)) if e not in link]
    e = free[0]
    out = []
    while True:
        i = ends[e][0]
        other = e ^ 1
        pc = pieces[i] if not ends[e][1] else pieces[i][::-1]
        out.append(pc)
        if other not in link:
            break
        e = link[other]
    return np.concatenate(out), joins


def order_polyline(
    points: Points,
    *,
    voxel_mm: float = 0.5,
    link_mm: float | None = None,
    spacing_mm: float = 1.0,
    min_piece_mm: float = 5.0,
    smooth_mm: float = 1.5,
) -> tuple[Points, int]:
    """An ordered, smoothed polyline through unordered centerline points.

    Args:
        points: (N, 3) centerline points (any frame, mm).
        voxel_mm: Points are first thinned to a centroid per voxel (the polyline's nodes).
        link_mm: Nodes closer than this belong to one piece (default 3 voxels).
        spacing_mm: Spacing of the result.
        min_piece_mm: Pieces shorter than this are dropped (stray points).
        smooth_mm: Half-width of the moving average along the path (mm).

    Returns:
        ((M, 3) polyline, pieces before chaining).

    Raises:
        ValueError: Fewer than two nodes, or no piece as long as ``min_piece_mm``.
    """
    nodes, _ = voxel_downsample(np.ascontiguousarray(points, float), voxel_mm)
    if len(nodes) < 2:
        raise ValueError("too few centerline points to order")
    link = 3.0 * voxel_mm if link_mm is None else link_mm
    pairs = cKDTree(nodes).query_pairs(link, output_type="ndarray")
    g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(nodes), len(nodes)))
    n_comp, comp = connected_components(g, directed=False)
    pieces = []
    for c in range(n_comp):
        sub = nodes[comp == c]
        path = sub[_path_of_piece(sub, link)]
        if len(path) < 2 or float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()) < min_piece_mm:
            continue
        pieces.append(_smooth(path, smooth_mm))
    if not pieces:
        raise ValueError(f"no piece of centerline longer than {min_piece_mm:g} mm")
    line, _ = chain_pieces(pieces)
    return resample(line, spacing_mm), len(pieces)


def distance_to_polyline(points: Points, polyline: Points) -> npt.NDArray[np.float64]:
    """(N,) distance of each point to the polyline (nearest segment)."""
    p = np.asarray(points, float)
    a, b = polyline[:-1], polyline[1:]
    tree = cKDTree(polyline)
    _, i = tree.query(p, k=2)
    best = np.full(len(p), np.inf)
    for col in range(2):
        for j in (i[:, col] - 1, i[:, col]):
            j = np.clip(j, 0, len(a) - 1)
            u = b[j] - a[j]
            t = np.clip(np.einsum("ij,ij->i", p - a[j], u) / np.maximum(np.einsum("ij,ij->i", u, u), 1e-18), 0, 1)
            d = np.linalg.norm(p - (a[j] + t[:, None] * u), axis=1)
            best = np.minimum(best, d)
    return best


def fit_tube(
    points: Points, normals: npt.ArrayLike, *, spacing_mm: float = 1.0, radius_mm: float | None = None
) -> TubeFit:
    """The bar radius and the ordered centerline of a tube's surface points.

    Args:
        points: (N, 3) surface samples of the clip (template frame, mm), e.g.
            ``meshes.surface_samples`` (about 4 per mm^2 is plenty).
        normals: (N, 3) outward unit normals (a closed mesh's face normals).
        spacing_mm: Spacing of the centerline polyline.
        radius_mm: The bar radius when known (skips its estimate).

    Raises:
        ValueError: The points are not a tube (too few collapse onto a line).
    """
    p = np.asarray(points, float)
    n = np.asarray(normals, float)
    r = tube_radius(p, n) if radius_mm is None else float(radius_mm)
    q = p - r * n
    ratio = _line_ratio(q, 48, np.arange(len(q)))
    line = ratio < LINE_RATIO_MAX
    frac = float(line.mean()) if len(line) else 0.0
    if line.sum() < 20 or frac < 0.3:
        raise ValueError(f"not a tube: only {frac:.0%} of the points collapse onto a centerline at radius {r:.2f} mm")
    poly, pieces = order_polyline(q[line], voxel_mm=max(0.25, min(1.0, r / 8.0)), spacing_mm=spacing_mm)
    spread = float(np.median(distance_to_polyline(q[line], poly)))
    return TubeFit(r, poly, frac, spread, pieces)


__all__ = [
    "LINE_RATIO_MAX",
    "TubeFit",
    "chain_pieces",
    "distance_to_polyline",
    "fit_tube",
    "order_polyline",
    "resample",
    "tube_radius",
]
