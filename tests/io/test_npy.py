"""NPY / NPZ: atomic writer, (N, 3) and organized round trips, compressed and anonymous archives."""

from __future__ import annotations

import os

import numpy as np
from io_util import no_temp_left, organized_grid

from cpd_viewer import io as cio


def test_write_npy_atomic(tmp_path):
    grid = np.full((4, 5, 3), np.nan)
    grid[1, 2] = (1, 2, 3)
    out = cio.write_npy(tmp_path / "g.npy", grid)
    np.testing.assert_array_equal(np.load(out), grid)
    assert os.stat(out).st_mode & 0o044  # not mkstemp's private 0600
    no_temp_left(tmp_path)


def test_npy_and_npz_round_trips(tmp_path, rng):
    pts = rng.uniform(-100, 100, (50, 3))
    cio.write_npy(tmp_path / "p.npy", pts)
    s = cio.load_scan(tmp_path / "p.npy")
    assert s.format == "npy" and not s.is_organized
    np.testing.assert_array_equal(s.points, pts)

    grid, holes, cols = organized_grid(rng)
    cio.write_npy(tmp_path / "g.npy", grid)
    s = cio.load_scan(tmp_path / "g.npy")
    assert s.format == "npy (organized)" and s.organized_shape == (6, 8)
    np.testing.assert_array_equal(s.to_organized(), grid)
    assert s.n_nonfinite == int(holes.sum())

    cio.write_npz(tmp_path / "g.npz", points=grid, colors=cols)
    s = cio.load_scan(tmp_path / "g.npz")
    assert s.format == "npz (organized)"
    np.testing.assert_array_equal(s.to_organized(), grid)
    np.testing.assert_array_equal(s.colors, cols.reshape(-1, 3)[s.pixel_index])

    np.savez_compressed(tmp_path / "c.npz", points=pts, intensity=np.arange(50.0))
    s = cio.load_scan(tmp_path / "c.npz")
    np.testing.assert_array_equal(s.points, pts)
    np.testing.assert_array_equal(s.intensity, np.arange(50.0))

    np.savez(tmp_path / "anon.npz", pts.astype(np.float32), np.arange(4))  # no 'points' key: first (N, 3)
    s = cio.load_scan(tmp_path / "anon.npz")
    np.testing.assert_array_equal(s.points, pts.astype(np.float32))

    np.save(tmp_path / "f.npy", np.asfortranarray(pts))
    np.testing.assert_array_equal(cio.load_scan(tmp_path / "f.npy").points, pts)
