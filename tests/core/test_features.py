"""Known answers of core.features: sorted, resampled CPD distances."""

from __future__ import annotations

import numpy as np

from cpd_viewer.config import FeaturesConfig
from cpd_viewer.core import (
    cpd_features,
    resample_sorted,
)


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
