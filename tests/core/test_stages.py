"""Known-answer tests of each core stage on analytic shapes."""

from __future__ import annotations

import numpy as np
import pytest

from cpd_viewer.config import CenterlineConfig, FeaturesConfig, NormalsConfig, PlaneConfig, PreprocessConfig
from cpd_viewer.core import (
    cpd_features,
    estimate_normals,
    extract_centerline,
    fit_plane_msac,
    icp_point_to_point,
    preprocess,
    resample_sorted,
)
from cpd_viewer.core.geometry import kabsch, rotation_angle_deg, voxel_downsample
from cpd_viewer.core.normals import smallest_eigvec_sym3
from cpd_viewer.types import transform_points

from .shapes import arc_tube, random_rigid


def test_closed_form_eigen_matches_numpy(rng):
    A = rng.normal(size=(500, 3, 3))
    S = A @ A.transpose(0, 2, 1)
    S[:100] *= [[1, 1, 1e-3]]  # nearly planar neighbourhoods too
    S[:100] = (S[:100] + S[:100].transpose(0, 2, 1)) / 2
    cov6 = np.stack([S[:, 0, 0], S[:, 1, 1], S[:, 2, 2], S[:, 0, 1], S[:, 0, 2], S[:, 1, 2]], axis=1)
    vec, eig = smallest_eigvec_sym3(cov6)
    w, v = np.linalg.eigh(S)
    np.testing.assert_allclose(eig, w[:, ::-1], rtol=1e-6, atol=1e-9)
    dots = np.abs(np.einsum("ij,ij->i", vec, v[:, :, 0]))
    assert np.all(dots > 1 - 1e-6)


def test_kabsch_recovers_transform(rng):
    src = rng.normal(size=(200, 3)) * [30, 20, 10]
    T = random_rigid(rng, 40, 50)
    est = kabsch(src, transform_points(T, src))
    np.testing.assert_allclose(est, T, atol=1e-9)


def _asymmetric_object(rng):
    """Three boxes' surfaces: no symmetry, so a rigid fit is unique."""
    parts = []
    for lo, hi in [((-40, -20, 0), (40, 20, 5)), ((-10, -10, 5), (10, 10, 30)), ((20, 5, 5), (35, 18, 12))]:
        lo, hi = np.array(lo, float), np.array(hi, float)
        p = rng.uniform(lo, hi, (3000, 3))
        face = rng.integers(0, 6, len(p))
        ax, side = face % 3, face // 3
        p[np.arange(len(p)), ax] = np.where(side == 0, lo[ax], hi[ax])
        parts.append(p)
    return np.concatenate(parts)


def test_icp_recovers_known_random_transform(rng):
    target = _asymmetric_object(rng)
    T_true = random_rigid(rng, 8.0, 6.0)  # T_target_source
    source = transform_points(np.linalg.inv(T_true), target[::2]) + rng.normal(0, 0.02, (len(target[::2]), 3))
    res = icp_point_to_point(source, target, np.eye(4), max_correspondence=15.0, max_iterations=100)
    res = icp_point_to_point(source, target, res.T_target_source, max_correspondence=2.0, max_iterations=100)
    err_R = rotation_angle_deg(res.T_target_source[:3, :3] @ T_true[:3, :3].T)
    err_t = np.linalg.norm(res.T_target_source[:3, 3] - T_true[:3, 3])
    assert err_R < 0.1 and err_t < 0.1, (err_R, err_t)
    assert res.fitness > 0.95 and res.rmse < 0.5


def test_icp_matches_open3d_reference(rng):
    import open3d as o3d

    target = _asymmetric_object(rng)
    T_true = random_rigid(rng, 3.0, 3.0)
    source = transform_points(np.linalg.inv(T_true), target[::3])
    ours = icp_point_to_point(source, target, np.eye(4), max_correspondence=5.0, max_iterations=60)
    s = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source))
    t = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target))
    ref = o3d.pipelines.registration.registration_icp(
        s,
        t,
        5.0,
        np.eye(4),
        o3d.pipelines.registration.TransformationEstimationPointToPoint(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=60),
    )
    assert np.allclose(ours.T_target_source, ref.transformation, atol=1e-3)


def test_normals_on_tube_within_2_degrees(rng):
    pts, true_n, _ = arc_tube(rng)
    pts, _ = voxel_downsample(pts, 0.5)
    # Truth after voxelisation: recompute from the analytic tube (nearest axis point).
    res = estimate_normals(pts, NormalsConfig(k=16))
    t = np.arctan2(pts[:, 0], 80.0 - pts[:, 1])
    axis = np.stack([80 * np.sin(t), 80 * (1 - np.cos(t)), np.full_like(t, 600.0)], axis=1)
    truth = (pts - axis) / np.linalg.norm(pts - axis, axis=1, keepdims=True)
    err = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", res.normals, truth), -1, 1)))
    inner = np.abs(t) < 0.75  # away from the open ends
    assert np.median(err[inner]) < 2.0, np.median(err[inner])
    assert (err[inner] < 90).mean() > 0.99  # oriented outward (towards the camera)
    assert res.diagnostics.status in ("pass", "warn")
    assert res.consistency > 0.97


def test_propagated_orientation_agrees_with_camera(rng):
    pts, _, _ = arc_tube(rng, noise=0.02)
    pts, _ = voxel_downsample(pts, 0.6)
    cam = estimate_normals(pts, NormalsConfig(k=16, orientation="camera"))
    prop = estimate_normals(pts, NormalsConfig(k=16, orientation="propagate"))
    agree = np.einsum("ij,ij->i", cam.normals, prop.normals) > 0
    assert agree.mean() > 0.98


def test_normals_k_cache_gives_identical_result(rng):
    pts, _, _ = arc_tube(rng)
    pts, _ = voxel_downsample(pts, 0.5)
    a = estimate_normals(pts, NormalsConfig(k=24))
    b = estimate_normals(pts, NormalsConfig(k=12), neighbors=a.neighbors)
    c = estimate_normals(pts, NormalsConfig(k=12))
    np.testing.assert_allclose(b.normals, c.normals, atol=1e-9)


def test_centerline_of_tube_within_0_2_mm_of_axis(rng):
    pts, _, _ = arc_tube(rng)
    pts, _ = voxel_downsample(pts, 0.5)
    n = estimate_normals(pts, NormalsConfig(k=16))
    c = extract_centerline(pts, n.normals, 6.5, CenterlineConfig(), neighbors=n.neighbors[:, :16])
    t = np.arctan2(c.points[:, 0], 80.0 - c.points[:, 1])
    inner = np.abs(t) < 0.75
    axis = np.stack([80 * np.sin(t), 80 * (1 - np.cos(t)), np.full_like(t, 600.0)], axis=1)
    # Distance to the axis curve: radial offset in the arc plane and height.
    radial = np.hypot(c.points[:, 0], 80.0 - c.points[:, 1]) - 80.0
    dz = c.points[:, 2] - 600.0
    d = np.hypot(radial, dz)[inner]
    assert np.median(d) < 0.2 and np.percentile(d, 90) < 0.3, (np.median(d), np.percentile(d, 90))
    assert np.linalg.norm(c.points[inner] - axis[inner], axis=1).max() < 1.5
    # The paper's plain shift (no refinement) is within 0.2 mm at the median too, looser at the edges.
    plain = extract_centerline(pts, n.normals, 6.5, CenterlineConfig(refine_iterations=0))
    rp = np.hypot(np.hypot(plain.points[:, 0], 80.0 - plain.points[:, 1]) - 80.0, plain.points[:, 2] - 600.0)
    tp = np.abs(np.arctan2(plain.points[:, 0], 80.0 - plain.points[:, 1])) < 0.75
    assert np.median(rp[tp]) < 0.2
    assert np.percentile(d, 90) < np.percentile(rp[tp], 90)  # refinement helps where PCA is one-sided


def test_centerline_drops_scattered_points(rng):
    pts, _, _ = arc_tube(rng)
    pts, _ = voxel_downsample(pts, 0.5)
    n = estimate_normals(pts, NormalsConfig(k=16))
    bad = n.normals.copy()
    junk = rng.choice(len(bad), 200, replace=False)
    bad[junk] = rng.normal(size=(200, 3))
    bad[junk] /= np.linalg.norm(bad[junk], axis=1, keepdims=True)
    c = extract_centerline(pts, bad, 6.5, CenterlineConfig(min_voxel_count=3))
    assert c.n_outliers > 100  # most random shifts land in empty voxels


def test_msac_plane_recovers_rotated_plane_with_outliers(rng):
    from cpd_viewer.types import rotation_about

    R = rotation_about(rng.normal(size=3), np.radians(25))
    xy = rng.uniform(-15, 15, (2000, 2))
    p = np.c_[xy, rng.normal(0, 0.03, 2000)] @ R.T + [5, -3, 560]
    out = rng.uniform(-20, 20, (600, 3)) + [5, -3, 560]
    res = fit_plane_msac(np.vstack([p, out]), PlaneConfig(threshold_mm=0.15), up=-R[:, 2])
    assert np.degrees(np.arccos(abs(res.normal @ R[:, 2]))) < 0.2
    assert res.normal @ -R[:, 2] > 0  # oriented 'up'
    assert len(res.inliers) >= 1900 and res.rms_mm < 0.05
    assert abs(res.signed_distance(np.array([[5, -3, 560.0]]))[0]) < 0.02


def test_msac_is_deterministic(rng):
    p = rng.normal(size=(500, 3)) * [10, 10, 0.05]
    a = fit_plane_msac(p, PlaneConfig(seed=3))
    b = fit_plane_msac(p, PlaneConfig(seed=3))
    np.testing.assert_array_equal(a.normal, b.normal)


def test_features_sorted_resampled_and_shift_monotone(rng):
    class P:  # a horizontal plane z = 500 facing -z (towards the camera)
        normal = np.array([0, 0, -1.0])
        offset = 500.0

        def signed_distance(self, p):
            return p @ self.normal + self.offset

    c = np.c_[rng.uniform(-50, 50, (3000, 2)), rng.uniform(520, 560, 3000)]
    f = cpd_features(c, P(), FeaturesConfig(p=400))
    assert f.features.shape == (400,) and np.all(np.diff(f.features) >= 0)
    assert abs(f.features[0] - (c[:, 2].min() - 500)) < 1e-9 and abs(f.features[-1] - (c[:, 2].max() - 500)) < 1e-9
    moved = cpd_features(c + [0, 0, 1.0], P(), FeaturesConfig(p=400))  # rod 1 mm farther from the bolt top
    np.testing.assert_allclose(moved.features - f.features, 1.0, atol=1e-9)
    # Order of the centerline points does not matter.
    shuffled = cpd_features(c[rng.permutation(len(c))], P(), FeaturesConfig(p=400))
    np.testing.assert_array_equal(shuffled.features, f.features)


def test_resample_sorted_exact_when_p_equals_n():
    v = np.array([3.0, 1.0, 2.0])
    np.testing.assert_array_equal(resample_sorted(v, 3), [1.0, 2.0, 3.0])


def test_preprocess_roi_and_flying_pixels(rng):
    h, w = 60, 80
    rows, cols = np.mgrid[0:h, 0:w]
    grid = np.stack([cols * 1.0 - 40, rows * 1.0 - 30, np.full((h, w), 600.0)], axis=-1)
    grid[10, 10, 2] = 603.0  # an isolated flying pixel (inside the ROI)
    grid[20:22, 20:40] = np.nan  # a hole
    from cpd_viewer.scan import Scan

    scan = Scan.from_organized(grid)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[2, 3] = 600.0
    res = preprocess(
        scan.points,
        (-30, -20, -5),
        (30, 20, 5),
        T,
        PreprocessConfig(roi_margin_mm=0.0),
        organized_shape=scan.organized_shape,
        pixel_index=scan.pixel_index,
    )
    assert res.n_flying >= 1
    assert not np.any(np.isclose(res.points[:, 2], 603.0))
    assert np.all(np.abs(res.points[:, 0]) <= 30) and np.all(np.abs(res.points[:, 1]) <= 20)
    assert res.n_roi == int(
        np.sum(
            (np.abs(scan.points[:, 0]) <= 30)
            & (np.abs(scan.points[:, 1]) <= 20)
            & (np.abs(scan.points[:, 2] - 600) <= 5)
        )
    )


def test_core_imports_no_viser_or_torch():
    import subprocess
    import sys

    code = (
        "import sys, cpd_viewer.core, cpd_viewer.pipeline, cpd_viewer.synth, cpd_viewer.descriptors, "
        "cpd_viewer.featuresets; "
        "bad = {'viser', 'torch'} & set(sys.modules); assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("k", [6, 16, 32])
def test_normals_all_k(rng, k):
    pts, _, _ = arc_tube(rng)
    pts, _ = voxel_downsample(pts, 0.5)
    res = estimate_normals(pts, NormalsConfig(k=k))
    assert res.normals.shape == pts.shape and np.allclose(np.linalg.norm(res.normals, axis=1), 1.0)
