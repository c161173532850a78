"""Array aliases and boundary checks shared by every module."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

Points = npt.NDArray[np.float64]
"""(N, 3) float64 points, millimetres, in the frame the name says."""

Transform = npt.NDArray[np.float64]
"""(4, 4) float64 rigid transform ``T_a_b``: ``p_a = T_a_b @ p_b``."""


def as_points(x: npt.ArrayLike, name: str = "points", *, allow_empty: bool = True) -> Points:
    """Return ``x`` as a finite (N, 3) float64 array or raise ``ValueError`` naming ``name``."""
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {arr.shape}")
    if not allow_empty and len(arr) == 0:
        raise ValueError(f"{name} is empty")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} contains NaN or inf")
    return arr


def as_transform(x: npt.ArrayLike, name: str = "transform") -> Transform:
    """Return ``x`` as a (4, 4) rigid transform or raise ``ValueError``."""
    T = np.asarray(x, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must have shape (4, 4), got {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError(f"{name} rotation is not a proper rotation")
    if not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError(f"{name} last row must be [0, 0, 0, 1]")
    return T


def transform_points(T_a_b: Transform, p_b: Points) -> Points:
    """Map (N, 3) points from frame b to frame a."""
    return p_b @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def invert_transform(T_a_b: Transform) -> Transform:
    """Return ``T_b_a``."""
    R = T_a_b[:3, :3]
    T = np.eye(4)
    T[:3, :3] = R.T
    T[:3, 3] = -R.T @ T_a_b[:3, 3]
    return T


def rotation_about(axis: npt.ArrayLike, angle_rad: float) -> npt.NDArray[np.float64]:
    """(3, 3) rotation by ``angle_rad`` about ``axis`` (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * K + (1 - np.cos(angle_rad)) * (K @ K)


def make_transform(R: npt.ArrayLike | None = None, t: npt.ArrayLike | None = None) -> Transform:
    """Build a (4, 4) transform from a rotation and a translation."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = np.asarray(R, dtype=np.float64)
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=np.float64)
    return T
