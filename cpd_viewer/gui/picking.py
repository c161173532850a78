"""Server-side picking: viser point clouds are not clickable, so a click gives a ray and the
nearest displayed point to that ray is found here (numpy only, frames named as everywhere)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cpd_viewer.types import Points, Transform


@dataclass(frozen=True)
class Pick:
    """A picked point."""

    index: int
    """Index into the searched array."""
    point: npt.NDArray[np.float64]
    """(3,) the point, in the searched array's frame (mm)."""
    ray_distance_mm: float
    """Perpendicular distance of the point from the click ray (mm)."""
    layer: str
    """Which layer's points it came from."""


def ray_to_frame(
    T_world_frame: Transform, origin_world: npt.ArrayLike, direction_world: npt.ArrayLike
) -> tuple[np.ndarray, np.ndarray]:
    """Express a world-frame ray (origin, unit direction) in ``frame``."""
    R = T_world_frame[:3, :3]
    o = (np.asarray(origin_world, float) - T_world_frame[:3, 3]) @ R
    d = np.asarray(direction_world, float) @ R
    return o, d / np.linalg.norm(d)


def nearest_to_ray(
    points: Points, origin: npt.ArrayLike, direction: npt.ArrayLike, *, max_distance_mm: float = np.inf
) -> tuple[int, float] | None:
    """Index of the point closest to the ray (in front of its origin) and that distance.

    Among points within ``max(2 * best, best + 1 mm)`` of the ray, the one nearest the camera wins,
    so a click hits the visible surface rather than a point behind it.

    Args:
        points: (N, 3) points (same frame as the ray), mm.
        origin, direction: the ray; direction need not be unit length.
        max_distance_mm: None found beyond this.
    """
    if len(points) == 0:
        return None
    d = np.asarray(direction, float)
    d = d / np.linalg.norm(d)
    rel = points - np.asarray(origin, float)
    t = rel @ d
    perp = np.linalg.norm(rel - t[:, None] * d, axis=1)
    perp[t <= 0] = np.inf
    best = float(perp.min())
    if not np.isfinite(best) or best > max_distance_mm:
        return None
    near = np.flatnonzero(perp <= max(2 * best, best + 1.0))
    i = int(near[np.argmin(t[near])])
    return i, float(perp[i])


def point_to_plane_mm(point: npt.ArrayLike, normal: npt.ArrayLike, offset: float) -> float:
    """Signed distance (mm) of a point to the plane ``normal . x + offset = 0``."""
    return float(np.asarray(point, float) @ np.asarray(normal, float) + offset)


def distance_mm(a: npt.ArrayLike, b: npt.ArrayLike) -> float:
    return float(np.linalg.norm(np.asarray(a, float) - np.asarray(b, float)))
