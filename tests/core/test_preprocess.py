"""Known answers of core.preprocess: the ROI and the flying-pixel filter."""

from __future__ import annotations

import numpy as np

from cpd_viewer.config import PreprocessConfig
from cpd_viewer.core import (
    preprocess,
)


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
