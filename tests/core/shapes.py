"""Analytic test shapes with known truth (scan frame: camera at the origin looking along +z)."""

from __future__ import annotations

import numpy as np


def arc_tube(
    rng: np.random.Generator,
    *,
    radius: float = 6.5,
    bend: float = 80.0,
    depth: float = 600.0,
    spacing: float = 0.5,
    noise: float = 0.03,
    visible_only: bool = True,
):
    """Points on a tube of ``radius`` whose axis is a planar arc of radius ``bend`` at z = depth.

    Returns (points (N,3), true outward normals (N,3), axis points of each sample (N,3)).
    Only the camera-facing half (z < axis z) is sampled when ``visible_only``.
    """
    length = bend * 1.6
    n_t = int(length / spacing)
    n_a = int(np.pi * radius / spacing) if visible_only else int(2 * np.pi * radius / spacing)
    t = rng.uniform(-0.8, 0.8, n_t * n_a)
    a = rng.uniform(np.pi, 2 * np.pi, len(t)) if visible_only else rng.uniform(0, 2 * np.pi, len(t))
    axis = np.stack([bend * np.sin(t), bend * (1 - np.cos(t)), np.full_like(t, depth)], axis=1)
    # Frame along the arc: tangent (cos t, sin t, 0), in-plane normal (-sin t, cos t, 0), z.
    u = np.stack([-np.sin(t), np.cos(t), np.zeros_like(t)], axis=1)
    w = np.array([0.0, 0.0, 1.0])
    normal = np.cos(a)[:, None] * u + np.sin(a)[:, None] * w
    pts = axis + radius * normal
    pts = pts + rng.normal(0, noise, pts.shape)
    return pts, normal, axis


def random_rigid(rng: np.random.Generator, max_deg: float, max_mm: float) -> np.ndarray:
    from cpd_viewer.types import rotation_about

    axis = rng.normal(size=3)
    T = np.eye(4)
    T[:3, :3] = rotation_about(axis, np.radians(rng.uniform(-max_deg, max_deg)))
    T[:3, 3] = rng.uniform(-max_mm, max_mm, 3)
    return T
