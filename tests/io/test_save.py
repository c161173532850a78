"""Writers are atomic; ``save_scan`` round trips organized and unorganized scans per suffix."""

from __future__ import annotations

import numpy as np
import pytest
from io_util import no_temp_left, organized_grid

from cpd_viewer import io as cio
from cpd_viewer.atomic import atomic_write
from cpd_viewer.scan import Scan


def test_writer_is_atomic_on_error(tmp_path):
    target = tmp_path / "keep.ply"
    target.write_bytes(b"old")
    with pytest.raises(ValueError):
        cio.write_ply(target, np.zeros((3, 3)), colors=np.zeros((2, 3), np.uint8))
    assert target.read_bytes() == b"old"

    class Boom(Exception):
        pass

    with pytest.raises(Boom), atomic_write(target) as f:
        f.write(b"partial")
        raise Boom
    assert target.read_bytes() == b"old"
    no_temp_left(tmp_path)


@pytest.mark.parametrize("suffix", [".ply", ".pcd", ".npy", ".npz"])
def test_save_scan_round_trip_organized(tmp_path, rng, suffix):
    grid, holes, cols = organized_grid(rng)
    scan = Scan.from_organized(grid, colors=cols.reshape(-1, 3)[~holes.reshape(-1)])
    out = cio.save_scan(tmp_path / f"s{suffix}", scan)
    back = cio.load_scan(out, units="mm")
    tol = 1e-4 if suffix in (".ply", ".pcd") else 0  # float32 on disk
    np.testing.assert_allclose(back.points, scan.points, rtol=0, atol=tol)
    if suffix == ".ply":
        assert not back.is_organized  # PLY is unorganized: the points only
    else:
        assert back.organized_shape == (6, 8)
        np.testing.assert_array_equal(back.pixel_index, scan.pixel_index)
    if suffix != ".npy":
        np.testing.assert_array_equal(back.colors, scan.colors)
    no_temp_left(tmp_path)


def test_save_scan_unorganized_and_bad_suffix(tmp_path, rng):
    scan = Scan(points=rng.uniform(0, 100, (20, 3)), intensity=rng.random(20).astype(np.float32))
    for suffix in (".ply", ".pcd", ".npz"):
        back = cio.load_scan(cio.save_scan(tmp_path / f"u{suffix}", scan), units="mm")
        np.testing.assert_allclose(back.points, scan.points, atol=1e-4)
        np.testing.assert_allclose(back.intensity, scan.intensity)
    with pytest.raises(ValueError, match="cannot write"):
        cio.save_scan(tmp_path / "u.obj", scan)
