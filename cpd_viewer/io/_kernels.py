"""numba passes of ``load_scan``: the finite-point count and bounding box in one pass over the
coordinates (and the float32 -> float64 conversion in the same pass), instead of an ``isfinite``
pass and six strided column reductions. Imported on the first read, so importing ``cpd_viewer.io``
stays plain numpy; ``cache=True`` keeps the compiled code beside this file.
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, nogil=True, fastmath=False)
def _bounds_into(points, out):
    """Copy (N, 3) ``points`` into ``out`` (float64; skipped when ``out`` has no rows) and return
    (rows whose three values are finite, their per-axis minimum, their maximum)."""
    n = points.shape[0]
    copy = out.shape[0] == n
    x0 = y0 = z0 = np.inf
    x1 = y1 = z1 = -np.inf
    m = 0
    for i in range(n):
        x = np.float64(points[i, 0])
        y = np.float64(points[i, 1])
        z = np.float64(points[i, 2])
        if copy:
            out[i, 0] = x
            out[i, 1] = y
            out[i, 2] = z
        # the sum is finite for almost every row; a huge finite row whose sum overflows is tested per value
        if np.isfinite(x + y + z) or (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
            m += 1
            x0 = min(x0, x)
            x1 = max(x1, x)
            y0 = min(y0, y)
            y1 = max(y1, y)
            z0 = min(z0, z)
            z1 = max(z1, z)
    return m, np.array([x0, y0, z0]), np.array([x1, y1, z1])


_NATIVE = (np.dtype(np.float32), np.dtype(np.float64))


def float64_finite_bounds(points: np.ndarray) -> tuple[np.ndarray, int, np.ndarray, np.ndarray]:
    """(N, 3) coordinates as float64, with the count of finite rows and their bounding box.

    Args:
        points: (N, 3) numbers of any dtype (a float32 or float64 array, strided or not, takes
            the one-pass kernel; other dtypes and byte orders are converted by numpy first).

    Returns:
        ``(points64, n_finite, lo, hi)``: ``points64`` is ``points`` itself when it already is
        float64, else a new C-contiguous float64 copy; ``lo``/``hi`` are the per-axis minimum and
        maximum over the finite rows (inf / -inf when there is none), the values
        ``points[finite].min(axis=0)`` / ``.max(axis=0)`` give.
    """
    if points.dtype not in _NATIVE or not points.flags.aligned or points.ndim != 2 or points.shape[1] != 3:
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    if points.dtype == np.float64:
        n_ok, lo, hi = _bounds_into(points, np.empty((0, 3)))
        return points, int(n_ok), lo, hi
    out = np.empty((len(points), 3))
    n_ok, lo, hi = _bounds_into(points, out)
    return out, int(n_ok), lo, hi


def warm_up() -> None:
    """Compile (or load from the on-disk cache) both specialisations on tiny inputs."""
    p = np.zeros((2, 3))
    float64_finite_bounds(p)
    float64_finite_bounds(p.astype(np.float32))
