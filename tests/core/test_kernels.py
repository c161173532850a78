"""Each numba kernel against its plain numpy / scipy reference."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from cpd_viewer.config import PreprocessConfig
from cpd_viewer.core import kernels
from cpd_viewer.core.centerline import refine_reference
from cpd_viewer.core.crop import CropBox, classify_reference, crop
from cpd_viewer.core.geometry import (
    bounds,
    knn,
    knn_at,
    knn_reference,
    voxel_downsample,
    voxel_downsample_reference,
    voxel_occupancy,
    voxel_occupancy_reference,
)
from cpd_viewer.core.normals import covariances, smallest_eigvec_sym3
from cpd_viewer.core.plane import msac_reference, sample_triples
from cpd_viewer.core.preprocess import preprocess, preprocess_reference
from cpd_viewer.types import rotation_about

from .shapes import arc_tube, random_rigid


def _cloud(rng, kind: str) -> np.ndarray:
    if kind == "tube":
        return arc_tube(rng, spacing=0.4)[0]
    if kind == "uniform":
        return rng.uniform(-20, 20, (6000, 3))
    # clusters far apart plus isolated points: the grid's ring search and edges
    c = np.concatenate([rng.normal(0, 0.3, (2000, 3)), rng.normal(50, 2.0, (2000, 3)), rng.uniform(-100, 100, (30, 3))])
    return c


@pytest.mark.parametrize("kind", ["tube", "uniform", "clusters"])
@pytest.mark.parametrize("k", [1, 8, 32])
def test_knn_matches_ckdtree(rng, kind, k):
    p = _cloud(rng, kind)
    ours = knn(p, k)
    ref = knn_reference(p, k)
    assert ours.shape == ref.shape == (len(p), k) and ours.dtype == np.int32
    d_ours = np.linalg.norm(p[ours] - p[:, None], axis=2)
    d_ref = np.linalg.norm(p[ref] - p[:, None], axis=2)
    np.testing.assert_allclose(d_ours, d_ref, rtol=0, atol=1e-12)  # same distances, sorted
    assert (ours[:, 0] == np.arange(len(p))).all()  # no duplicates: itself first


def test_count_within_equals_ckdtree(rng):
    pts = rng.uniform(-20, 20, (3000, 3))
    q = np.concatenate([rng.uniform(-30, 30, (500, 3)), pts[:5] + [4.0, 0.0, 0.0], pts[5:10] + [0.0, 0.0, 3.0]])
    for r in (0.5, 3.0, 4.0):
        d, _ = cKDTree(pts).query(q, k=1, distance_upper_bound=r)
        assert kernels.count_within(q, pts, r) == int(np.isfinite(d).sum())
    on_the_bound = np.array([[4.0, 0.0, 0.0]])  # exactly r away: not within (cKDTree's strict test)
    assert kernels.count_within(on_the_bound, np.zeros((1, 3)), 4.0) == 0
    assert kernels.count_within(on_the_bound * 0.999, np.zeros((1, 3)), 4.0) == 1


def test_bounds_equal_numpy(rng):
    p = rng.normal(0, 100, (5000, 3))
    for q in (p, p[:1], np.asfortranarray(p), p[::7]):
        lo, hi = bounds(q)
        np.testing.assert_array_equal(lo, q.min(axis=0))
        np.testing.assert_array_equal(hi, q.max(axis=0))


def test_knn_with_duplicates_and_tiny_inputs(rng):
    p = np.repeat(rng.normal(size=(50, 3)), 3, axis=0)
    d = np.linalg.norm(p[knn(p, 5)] - p[:, None], axis=2)
    d_ref = np.linalg.norm(p[knn_reference(p, 5)] - p[:, None], axis=2)
    np.testing.assert_allclose(d, d_ref, atol=1e-12)
    assert knn(p[:3], 8).shape == (3, 3)


@pytest.mark.parametrize("kind", ["tube", "uniform", "clusters"])
@pytest.mark.parametrize("k", [1, 16, 150])
def test_knn_at_equals_ckdtree(rng, kind, k):
    p = _cloud(rng, kind)
    q = np.r_[np.arange(0, len(p), 37), len(p) - 1]
    ours = knn_at(p, q, k)
    _, ref = cKDTree(p).query(p[q], k=k)
    assert ours.shape == (len(q), k) and ours.dtype == np.int64
    np.testing.assert_array_equal(ours, np.asarray(ref).reshape(len(q), k))  # the same lists, in order


def test_knn_at_with_duplicates_and_k_up_to_n(rng):
    p = np.repeat(rng.normal(size=(50, 3)), 3, axis=0)
    q = np.arange(0, 150, 7)
    d = np.linalg.norm(p[knn_at(p, q, 5)] - p[q, None], axis=2)
    d_ref, _ = cKDTree(p).query(p[q], k=5)
    np.testing.assert_allclose(d, d_ref, atol=1e-12)  # ties in any order, the same distances
    every = knn_at(p[:10], np.arange(10), 10)
    assert sorted(every[3].tolist()) == list(range(10))
    with pytest.raises(ValueError, match="k <= 10"):
        knn_at(p[:10], np.arange(3), 11)


def test_voxel_downsample_and_occupancy_match_numpy(rng):
    p = rng.uniform(-5, 5, (20000, 3))
    for v in (0.3, 1.0, 2.5):
        c, inv = voxel_downsample(p, v)
        c_ref, inv_ref = voxel_downsample_reference(p, v)
        assert len(c) == len(c_ref)
        # Same centroids (the numba version numbers voxels by first occurrence).
        np.testing.assert_allclose(c[inv], c_ref[inv_ref], atol=1e-12)
        np.testing.assert_array_equal(voxel_occupancy(p, v), voxel_occupancy_reference(p, v))


def test_pca_normals_match_numpy(rng):
    pts, _, _ = arc_tube(rng, spacing=0.5)
    nb = knn(pts, 16)
    raw, eig = kernels.pca_normals(pts, nb, 16)
    vec, eig_ref = smallest_eigvec_sym3(covariances(pts, nb))
    np.testing.assert_allclose(eig, eig_ref, rtol=1e-9, atol=1e-12)
    assert np.all(np.abs(np.einsum("ij,ij->i", raw, vec)) > 1 - 1e-9)
    raw12, _ = kernels.pca_normals(pts, nb, 12)  # the first k of a larger neighbour list
    vec12, _ = smallest_eigvec_sym3(covariances(pts, nb[:, :12]))
    assert np.all(np.abs(np.einsum("ij,ij->i", raw12, vec12)) > 1 - 1e-9)


def test_centerline_refinement_matches_numpy(rng):
    pts, n_true, _ = arc_tube(rng, spacing=0.5)
    nb = knn(pts, 16)
    n0 = n_true + rng.normal(0, 0.05, n_true.shape)
    n0 /= np.linalg.norm(n0, axis=1, keepdims=True)
    for it in (0, 1, 3):
        sh, nr = kernels.refine_centerline(pts, n0, nb, 12, 6.5, it)
        sh_ref, nr_ref = refine_reference(pts, n0, nb[:, :12], 6.5, it)
        np.testing.assert_allclose(sh, sh_ref, atol=1e-9)
        np.testing.assert_allclose(nr, nr_ref, atol=1e-9)


def test_msac_scoring_matches_numpy(rng):
    R = rotation_about(rng.normal(size=3), 0.4)
    p = np.c_[rng.uniform(-10, 10, (1500, 2)), rng.normal(0, 0.05, 1500)] @ R.T
    p = np.vstack([p, rng.uniform(-10, 10, (500, 3))])
    tri = sample_triples(len(p), 200, seed=1)
    n, d, cost = kernels.msac_best(p, tri, 0.15**2)
    n_ref, d_ref, cost_ref = msac_reference(p, tri, 0.15**2)
    assert cost == pytest.approx(cost_ref, rel=1e-9)
    np.testing.assert_allclose(n, n_ref, atol=1e-12)
    assert d == pytest.approx(d_ref, abs=1e-9)
    assert (tri[:, 0] != tri[:, 1]).all() and (tri[:, 0] != tri[:, 2]).all() and (tri[:, 1] != tri[:, 2]).all()


def test_crop_pass_matches_numpy(rng):
    p = rng.uniform(-60, 60, (50000, 3))
    T = random_rigid(rng, 20.0, 10.0)
    roi = CropBox("roi", np.array([-40.0, -45, -30]), np.array([45.0, 40, 35]))
    boxes = tuple(
        CropBox(f"b{i % 3}", lo, lo + rng.uniform(2, 30, 3)) for i, lo in enumerate(rng.uniform(-50, 30, (40, 3)))
    )
    top = CropBox("top", np.array([-5.0, -5, 10]), np.array([5.0, 5, 20]))
    idx = np.sort(rng.choice(len(p), 40000, replace=False))
    ref_rod, ref_top, ref_removed, ref_roi = classify_reference(p[idx], T, roi, boxes, top)
    from cpd_viewer.config import CropConfig

    collect = CropBox("block", np.array([-20.0, 5, -40]), np.array([30.0, 25, 0]))  # reaches outside the ROI
    res = crop(p, T, roi, boxes, top, CropConfig(voxel_size_mm=0.0, min_rod_points=10), index=idx, collect=collect)
    assert res.n_roi == ref_roi and res.removed == ref_removed
    np.testing.assert_array_equal(np.sort(res.bolt_top_points, axis=0), np.sort(p[idx][ref_top], axis=0))
    from cpd_viewer.core.geometry import to_frame

    np.testing.assert_array_equal(res.collected_index, idx[collect.contains(to_frame(T, p[idx]))])
    R, t = np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3])
    np.testing.assert_array_equal(  # the descriptors' block points: the same from the listed points
        kernels.to_frame_in_box_at(p, res.collected_index, R, t, collect.min, collect.max),
        kernels.to_frame_in_box_at(p, idx, R, t, collect.min, collect.max),
    )
    assert (
        crop(p, T, roi, boxes, top, CropConfig(voxel_size_mm=0.0, min_rod_points=10), index=idx).collected_index is None
    )
    # rod points before the isolated-point filter: rebuild it from the kernel directly
    assert set(res.rod_index) <= set(idx[ref_rod])
    assert len(set(idx[ref_rod]) - set(res.rod_index)) == res.n_isolated


def test_crop_matches_numpy_on_box_faces_and_cell_edges(rng):
    """Points exactly on box faces and on the box-list grid's cell edges (2 mm from the ROI's
    corner), boxes with faces on cell edges and nested boxes: the first box in test order that
    contains a point removes it, as the plain per-box test says."""
    from cpd_viewer.config import CropConfig

    roi = CropBox("roi", np.array([-40.0, -40, -20]), np.array([40.0, 40, 20]))
    boxes = (
        CropBox("big", np.array([-30.0, -30, -10]), np.array([10.0, 10, 0])),  # faces on cell edges
        CropBox("inner", np.array([-20.0, -20, -8]), np.array([0.0, 0, -2])),  # inside "big": never first
        CropBox("odd", np.array([5.3, -7.1, -3.3]), np.array([25.7, 22.9, 11.1])),
        CropBox("thin", np.array([-39.0, 30.0, -20.0]), np.array([39.0, 30.5, 20.0])),  # thinner than a cell
    )
    top = CropBox("top", np.array([-5.0, -5, 5]), np.array([5.0, 5, 15]))
    grid_pts = np.stack(np.meshgrid(*[np.arange(-40.0, 40.01, 1.0)] * 2, np.arange(-20.0, 20.01, 1.0)), -1)
    face = np.array([[x, y, z] for b in boxes for x in (b.min[0], b.max[0]) for y in (b.min[1], b.max[1])
                     for z in np.linspace(b.min[2], b.max[2], 7)])  # fmt: skip
    p = np.concatenate([grid_pts.reshape(-1, 3), face, rng.uniform(-45, 45, (20000, 3))])
    T = np.eye(4)  # template frame = scan frame: the coordinates reach the kernel exactly
    ref_rod, ref_top, ref_removed, ref_roi = classify_reference(p, T, roi, boxes, top)
    res = crop(p, T, roi, boxes, top, CropConfig(voxel_size_mm=0.0, min_rod_points=10, box_margin_mm=0.0))
    assert res.n_roi == ref_roi and res.removed == ref_removed and res.removed["inner"] == 0
    assert res.removed["thin"] > 0
    np.testing.assert_array_equal(np.sort(res.bolt_top_points, axis=0), np.sort(p[ref_top], axis=0))
    assert set(res.rod_index) <= set(ref_rod) and len(set(ref_rod) - set(res.rod_index)) == res.n_isolated


def test_preprocess_kernels_match_numpy(rng):
    h, w = 90, 120
    rows, cols = np.mgrid[0:h, 0:w]
    z = 600.0 + 3.0 * (cols > 70) + rng.normal(0, 0.02, (h, w))
    grid = np.stack([cols * 0.8 - 48, rows * 0.8 - 36, z], axis=-1)
    grid[rng.random((h, w)) < 0.05] = np.nan
    fly = rng.random((h, w)) < 0.01
    grid[fly, 2] += rng.uniform(-20, 20, fly.sum())
    from cpd_viewer.scan import Scan

    scan = Scan.from_organized(grid)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0]) @ rotation_about([0, 0, 1], 0.3)
    T[:3, 3] = [2.0, -1.0, 600.0]
    cfg = PreprocessConfig(roi_margin_mm=2.0)
    lo, hi = np.array([-30.0, -25, -8]), np.array([30.0, 20, 8])
    res = preprocess(scan.points, lo, hi, T, cfg, organized_shape=scan.organized_shape, pixel_index=scan.pixel_index)
    ref = preprocess_reference(scan.points, lo - 2.0, hi + 2.0, T, cfg, scan.organized_shape, scan.pixel_index)
    np.testing.assert_array_equal(res.index, ref)
    assert res.n_flying > 0
    np.testing.assert_array_equal(res.points, scan.points[ref])
    # The registration sample gathered in the same pass is the lattice of the kept points.
    budget = len(ref) // 3
    fused = preprocess(
        scan.points,
        lo,
        hi,
        T,
        cfg,
        organized_shape=scan.organized_shape,
        pixel_index=scan.pixel_index,
        sample_points=budget,
    )
    assert fused.sample is not None and fused.thinned(budget) is fused.sample
    step = kernels.lattice_step_for(fused.n_roi, budget)
    np.testing.assert_array_equal(fused.sample, kernels.lattice_points(scan.points, ref, scan.pixel_index, w, step))
    assert 0.5 * budget < len(fused.sample) <= 1.2 * budget
    np.testing.assert_array_equal(fused.thinned(budget + 1), fused.sample)  # recomputed, same step here


def test_pixel_lines_and_nearest_within(rng):
    w = 37
    pix = np.sort(rng.choice(40 * w, 1000, replace=False)).astype(np.int64)
    idx = np.arange(1000, dtype=np.int64)
    sel = kernels.pixel_lines(idx, pix, w, 4)
    r, c = pix // w, pix % w
    np.testing.assert_array_equal(sel, idx[(r % 4 == 0) | (c % 4 == 0)])
    tree = rng.uniform(0, 30, (3000, 3))
    q = rng.uniform(-5, 35, (2000, 3))
    d, i = kernels.nearest_within(q, tree, 1.5, 1.5)
    d_ref, i_ref = cKDTree(tree).query(q, distance_upper_bound=1.5)
    np.testing.assert_allclose(d, d_ref, atol=1e-12)
    ok = np.isfinite(d_ref)
    np.testing.assert_array_equal(i[ok], i_ref[ok])
    assert (i[~ok] == -1).all()


def test_outline_scores_match_numpy(rng):
    segs = np.array([[-10.0, -5.0, 10.0, -5.0], [10.0, -5.0, 10.0, 5.0]])
    p = rng.uniform(-12, 12, (500, 2))
    yaws = np.radians([-3.0, 0.0, 2.0])
    got = kernels.outline_scores(p, segs, yaws, 0.7)
    for a, g in zip(yaws, got, strict=True):
        c, s = np.cos(a), np.sin(a)
        q = p @ np.array([[c, -s], [s, c]])  # rotate by -a
        dmin = np.full(len(q), np.inf)
        for ax, ay, bx, by in segs:
            u = np.array([bx - ax, by - ay])
            t = np.clip(((q - [ax, ay]) @ u) / (u @ u), 0, 1)
            dmin = np.minimum(dmin, np.linalg.norm(q - ([ax, ay] + t[:, None] * u), axis=1))
        assert g == int((dmin <= 0.7).sum())


def test_eigen_solver_kernel_matches_eigh_including_degenerate_cases(rng):
    mats = []
    for scale in ([1, 1, 1e-3], [1, 1e-3, 1e-3 * (1 + 1e-9)], [1, 1, 1], [1, 0.5, 0.0], [2e-4, 1e-4, 1e-8]):
        for _ in range(50):
            Q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
            mats.append(Q @ np.diag(np.array(scale) * rng.uniform(0.9, 1.1, 3)) @ Q.T)
    for S in mats:
        S = (S + S.T) / 2
        l1, l2, l3, vx, vy, vz = kernels._eig_sym3(S[0, 0], S[1, 1], S[2, 2], S[0, 1], S[0, 2], S[1, 2])
        w, v = np.linalg.eigh(S)
        np.testing.assert_allclose([l1, l2, l3], w[::-1], rtol=1e-7, atol=1e-12 * w.max())
        if w[1] - w[0] > 1e-6 * w[2]:  # the smallest eigenvector is defined
            assert abs(np.dot([vx, vy, vz], v[:, 0])) > 1 - 1e-6


def test_rod_voxels_match_numpy(rng):
    p = np.concatenate([rng.uniform(0, 20, (20000, 3)), rng.uniform(-200, 200, (300, 3))])  # + isolated points
    idx = np.sort(rng.choice(len(p), 15000, replace=False))
    cent, kept = kernels.rod_voxels(p, idx, 1.5, 2, 0.6)
    q = p[idx]
    keep_ref = voxel_occupancy_reference(q, 1.5) >= 2
    np.testing.assert_array_equal(kept, idx[keep_ref])
    ref, _ = voxel_downsample_reference(q[keep_ref], 0.6)
    np.testing.assert_allclose(np.sort(cent, axis=0), np.sort(ref, axis=0), atol=1e-12)
    pts0, kept0 = kernels.rod_voxels(p, idx, 1.5, 2, 0.0)
    np.testing.assert_array_equal(pts0, p[kept0])
