"""Known answers of core.centerline on an analytic tube."""

from __future__ import annotations

import numpy as np

from cpd_viewer.config import CenterlineConfig, NormalsConfig
from cpd_viewer.core import (
    estimate_normals,
    extract_centerline,
)
from cpd_viewer.core.geometry import voxel_downsample

from .shapes import arc_tube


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
