"""Known answers of core.plane: MSAC on a rotated plane with outliers."""

from __future__ import annotations

import numpy as np

from cpd_viewer.config import PlaneConfig
from cpd_viewer.core import (
    fit_plane_msac,
)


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
