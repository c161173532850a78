"""The kernels and vectorised paths added for the batch's throughput equal their references."""

from __future__ import annotations

import numpy as np

from cpd_viewer.core import kernels
from cpd_viewer.core.geometry import to_frame
from cpd_viewer.descriptors import _circle_fits_numpy, estimate_rod_radius


def test_circle_fits_kernel_equals_the_numpy_reference_and_recovers_radii(rng):
    m, k = 200, 150
    ang = rng.uniform(0.0, 1.1, (m, k))  # ~60 degree arcs, as the bar's visible side
    r0 = rng.uniform(6.3, 6.7, (m, 1))
    u = r0 * np.cos(ang) + rng.normal(0, 0.005, (m, k))
    v = r0 * np.sin(ang) + rng.normal(0, 0.005, (m, k))
    u -= u.mean(axis=1, keepdims=True)
    v -= v.mean(axis=1, keepdims=True)
    got = kernels.circle_fits(u, v, 5)
    np.testing.assert_allclose(got, _circle_fits_numpy(u, v, 5), rtol=0, atol=1e-9)
    assert np.median(np.abs(got - r0[:, 0])) < 0.01


def test_rod_radius_of_a_tube(rng):
    t = rng.uniform(0, 60.0, 20000)
    phi = rng.uniform(-1.2, 1.2, 20000)  # the upper side of a bar along x, radius 6.5
    pts = np.c_[t, 6.5 * np.sin(phi), 6.5 * np.cos(phi)] + rng.normal(0, 0.02, (20000, 3))
    normals = np.c_[np.zeros(20000), np.sin(phi), np.cos(phi)]
    est = estimate_rod_radius(pts, normals)
    assert abs(est.radius_mm - 6.5) < 0.02 and est.n_pieces == 500


def test_to_frame_in_box_at_equals_gather_then_transform(rng):
    p = rng.normal(0, 10.0, (5000, 3))
    idx = np.sort(rng.choice(5000, 3000, replace=False)).astype(np.int64)
    a = np.radians(30.0)
    R = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [1.0, -2.0, 3.0]
    lo, hi = np.array([-5.0, -5.0, -5.0]), np.array([5.0, 6.0, 7.0])
    got = kernels.to_frame_in_box_at(p, idx, R, T[:3, 3].copy(), lo, hi)
    ref = to_frame(T, p[idx])
    ref = ref[np.all((ref >= lo) & (ref <= hi), axis=1)]
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)
    assert np.array_equal(got, kernels.to_frame_in_box(np.ascontiguousarray(p[idx]), R, T[:3, 3].copy(), lo, hi, 1))
