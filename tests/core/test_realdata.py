"""Stages on real captures from other projects (../shared/realdata, metres -> mm)."""

from __future__ import annotations

import numpy as np

from cpd_viewer.config import PlaneConfig
from cpd_viewer.core import fit_plane_msac
from cpd_viewer.core.geometry import rotation_angle_deg
from cpd_viewer.core.registration import icp_multiscale
from cpd_viewer.io import load_scan


def test_icp_small_gicp_lidar_pair_within_30mm_and_quarter_degree(realdata):
    # An outdoor LiDAR scene spans ~40 m: its extent alone cannot tell metres from mm, so say it.
    src = load_scan(realdata / "small_gicp_source.ply", units="m")
    tgt = load_scan(realdata / "small_gicp_target.ply", units="m")
    assert src.scale_to_mm == 1000.0
    T_gt = np.loadtxt(realdata / "small_gicp_T_target_source.txt")
    T_gt[:3, 3] *= 1000.0
    res = icp_multiscale(
        src.points,
        tgt.points,
        np.eye(4),
        [(100.0, 2000.0, 100), (100.0, 1000.0, 100), (100.0, 500.0, 100), (100.0, 250.0, 100)],
    )
    T = res.T_target_source
    err_deg = rotation_angle_deg(T[:3, :3] @ T_gt[:3, :3].T)
    err_mm = float(np.linalg.norm(T[:3, 3] - T_gt[:3, 3]))
    assert err_mm < 30.0 and err_deg < 0.25, (err_mm, err_deg)
    # Starting 0.5 m and 0.7 deg away, ICP moved most of the way.
    assert float(np.linalg.norm(T_gt[:3, 3])) > 400.0


def test_msac_plane_on_pcl_sac_plane_test_agrees_with_open3d(realdata):
    import open3d as o3d

    scan = load_scan(realdata / "pcl_sac_plane_test.pcd", units="m")
    pts = scan.points
    ours = fit_plane_msac(
        pts, PlaneConfig(threshold_mm=10.0, iterations=500, min_inliers=100), up=(0, 0, 1), max_points=len(pts)
    )
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    o3d.utility.random.seed(0)
    (a, b, c, d), inl = pc.segment_plane(distance_threshold=10.0, ransac_n=3, num_iterations=2000)
    n_ref = np.array([a, b, c]) / np.linalg.norm([a, b, c])
    angle = np.degrees(np.arccos(min(1.0, abs(float(ours.normal @ n_ref)))))
    assert angle < 1.0, angle
    # Both see the same inlier set, to within a few percent.
    assert abs(len(ours.inliers) - len(inl)) < 0.05 * len(inl)
    # Independent least-squares check on the shared inliers.
    shared = np.intersect1d(ours.inliers, np.asarray(inl))
    centred = pts[shared] - pts[shared].mean(axis=0)
    n_lsq = np.linalg.svd(centred, full_matrices=False)[2][2]
    assert np.degrees(np.arccos(min(1.0, abs(float(ours.normal @ n_lsq))))) < 0.5
