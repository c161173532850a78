"""Known answers of core.geometry: Kabsch."""

from __future__ import annotations

import numpy as np

from cpd_viewer.core.geometry import kabsch
from cpd_viewer.types import transform_points

from .shapes import random_rigid


def test_kabsch_recovers_transform(rng):
    src = rng.normal(size=(200, 3)) * [30, 20, 10]
    T = random_rigid(rng, 40, 50)
    est = kabsch(src, transform_points(T, src))
    np.testing.assert_allclose(est, T, atol=1e-9)
