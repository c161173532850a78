"""Known answers of core.icp: point-to-point ICP against a known transform and against Open3D."""

from __future__ import annotations

import numpy as np

from cpd_viewer.core import (
    icp_point_to_point,
)
from cpd_viewer.core.geometry import rotation_angle_deg
from cpd_viewer.types import transform_points

from .shapes import random_rigid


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
