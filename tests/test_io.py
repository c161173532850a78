"""Scan I/O: every real file, every writer/reader pair, every bad-input case."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from cpd_viewer import io as cio
from cpd_viewer.scan import Scan


def _no_temp_left(d: Path) -> None:
    assert not [p.name for p in d.iterdir() if p.name.endswith(".tmp")]


# ---------------------------------------------------------------------------- writers (open3d oracle)


def test_write_ply_binary_read_by_open3d(tmp_path, rng):
    o3d = pytest.importorskip("open3d")
    pts = rng.uniform(-300, 300, (500, 3))
    cols = rng.integers(0, 256, (500, 3), dtype=np.uint8)
    for dtype in (np.float32, np.float64):
        out = cio.write_ply(tmp_path / "a.ply", pts, cols, rng.random(500), dtype=dtype)
        pc = o3d.io.read_point_cloud(str(out))
        np.testing.assert_allclose(np.asarray(pc.points), pts.astype(dtype), rtol=0, atol=1e-4)
        np.testing.assert_array_equal(np.round(np.asarray(pc.colors) * 255).astype(np.uint8), cols)
    _no_temp_left(tmp_path)


def test_write_pcd_binary_and_ascii_read_by_open3d(tmp_path, rng):
    o3d = pytest.importorskip("open3d")
    pts = rng.uniform(-300, 300, (200, 3))
    cols = rng.integers(0, 256, (200, 3), dtype=np.uint8)
    for binary in (True, False):
        out = cio.write_pcd(tmp_path / "a.pcd", pts, cols, binary=binary)
        pc = o3d.io.read_point_cloud(str(out))
        np.testing.assert_allclose(np.asarray(pc.points), pts.astype(np.float32), rtol=1e-6, atol=1e-4)
        np.testing.assert_array_equal(np.round(np.asarray(pc.colors) * 255).astype(np.uint8), cols)
    _no_temp_left(tmp_path)


def test_writer_is_atomic_on_error(tmp_path):
    target = tmp_path / "keep.ply"
    target.write_bytes(b"old")
    with pytest.raises(ValueError):
        cio.write_ply(target, np.zeros((3, 3)), colors=np.zeros((2, 3), np.uint8))
    assert target.read_bytes() == b"old"

    class Boom(Exception):
        pass

    with pytest.raises(Boom):
        with cio._atomic_write(target) as f:
            f.write(b"partial")
            raise Boom
    assert target.read_bytes() == b"old"
    _no_temp_left(tmp_path)


def test_write_npy_atomic(tmp_path):
    grid = np.full((4, 5, 3), np.nan)
    grid[1, 2] = (1, 2, 3)
    out = cio.write_npy(tmp_path / "g.npy", grid)
    np.testing.assert_array_equal(np.load(out), grid)
    _no_temp_left(tmp_path)
