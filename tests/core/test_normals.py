"""Known answers of core.normals on an analytic tube."""

from __future__ import annotations

import numpy as np
import pytest

from cpd_viewer.config import NormalsConfig
from cpd_viewer.core import (
    estimate_normals,
)
from cpd_viewer.core.geometry import voxel_downsample
from cpd_viewer.core.normals import smallest_eigvec_sym3

from .shapes import arc_tube


def test_closed_form_eigen_matches_numpy(rng):
    A = rng.normal(size=(500, 3, 3))
    S = A @ A.transpose(0, 2, 1)
    S[:100] *= [[1, 1, 1e-3]]  # nearly planar neighbourhoods too
    S[:100] = (S[:100] + S[:100].transpose(0, 2, 1)) / 2
    cov6 = np.stack([S[:, 0, 0], S[:, 1, 1], S[:, 2, 2], S[:, 0, 1], S[:, 0, 2], S[:, 1, 2]], axis=1)
    vec, eig = smallest_eigvec_sym3(cov6)
    w, v = np.linalg.eigh(S)
    np.testing.assert_allclose(eig, w[:, ::-1], rtol=1e-6, atol=1e-9)
    dots = np.abs(np.einsum("ij,ij->i", vec, v[:, :, 0]))
    assert np.all(dots > 1 - 1e-6)


def test_normals_on_tube_within_2_degrees(rng):
    pts, true_n, _ = arc_tube(rng)
    pts, _ = voxel_downsample(pts, 0.5)
    # Truth after voxelisation: recompute from the analytic tube (nearest axis point).
    res = estimate_normals(pts, NormalsConfig(k=16))
    t = np.arctan2(pts[:, 0], 80.0 - pts[:, 1])
    axis = np.stack([80 * np.sin(t), 80 * (1 - np.cos(t)), np.full_like(t, 600.0)], axis=1)
    truth = (pts - axis) / np.linalg.norm(pts - axis, axis=1, keepdims=True)
    err = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", res.normals, truth), -1, 1)))
    inner = np.abs(t) < 0.75  # away from the open ends
    assert np.median(err[inner]) < 2.0, np.median(err[inner])
    assert (err[inner] < 90).mean() > 0.99  # oriented outward (towards the camera)
    assert res.diagnostics.status in ("pass", "warn")
    assert res.consistency > 0.97


def test_propagated_orientation_agrees_with_camera(rng):
    pts, _, _ = arc_tube(rng, noise=0.02)
    pts, _ = voxel_downsample(pts, 0.6)
    cam = estimate_normals(pts, NormalsConfig(k=16, orientation="camera"))
    prop = estimate_normals(pts, NormalsConfig(k=16, orientation="propagate"))
    agree = np.einsum("ij,ij->i", cam.normals, prop.normals) > 0
    assert agree.mean() > 0.98


def test_normals_k_cache_gives_identical_result(rng):
    pts, _, _ = arc_tube(rng)
    pts, _ = voxel_downsample(pts, 0.5)
    a = estimate_normals(pts, NormalsConfig(k=24))
    b = estimate_normals(pts, NormalsConfig(k=12), neighbors=a.neighbors)
    c = estimate_normals(pts, NormalsConfig(k=12))
    np.testing.assert_allclose(b.normals, c.normals, atol=1e-9)


def test_keeping_only_k_neighbours_changes_no_value(rng):
    from cpd_viewer.core.normals import K_CACHE, keep_neighbours

    pts, _, _ = arc_tube(rng)
    pts, _ = voxel_downsample(pts, 0.5)
    cfg = NormalsConfig(k=16)
    full = estimate_normals(pts, cfg)
    prev = keep_neighbours(0)
    try:
        assert prev == K_CACHE
        only = estimate_normals(pts, cfg)
    finally:
        keep_neighbours(prev)
    assert full.neighbors.shape[1] == K_CACHE and only.neighbors.shape[1] == 16
    np.testing.assert_array_equal(only.neighbors, full.neighbors[:, :16])
    for name in ("normals", "raw_normals", "eigenvalues", "surface_variation"):
        np.testing.assert_array_equal(getattr(only, name), getattr(full, name))
    assert (only.consistency, only.flipped_fraction, only.diagnostics) == (
        full.consistency,
        full.flipped_fraction,
        full.diagnostics,
    )
    with pytest.raises(ValueError):
        keep_neighbours(-1)


@pytest.mark.parametrize("k", [6, 16, 32])
def test_normals_all_k(rng, k):
    pts, _, _ = arc_tube(rng)
    pts, _ = voxel_downsample(pts, 0.5)
    res = estimate_normals(pts, NormalsConfig(k=k))
    assert res.normals.shape == pts.shape and np.allclose(np.linalg.norm(res.normals, axis=1), 1.0)
