"""Length units of scan files: millimetres inside, the file's unit given or inferred from the extent."""

from __future__ import annotations

import numpy as np

UNITS: dict[str, float] = {
    "mm": 1.0,
    "m": 1000.0,
    "cm": 10.0,
    "dm": 100.0,
    "um": 1e-3,
    "µm": 1e-3,
    "micron": 1e-3,
    "in": 25.4,
}
"""Length unit name -> millimetres per unit (what ``load_scan(units=...)`` accepts besides 'auto')."""

AUTO_METRES_BELOW = 10.0
"""``units='auto'``: a file whose largest bounding-box side is below this is read as metres."""


def extent(points: np.ndarray) -> float:
    """Largest bounding-box side of finite (N, 3) points (per-column reductions: fast on (N, 3))."""
    return max(float(points[:, k].max() - points[:, k].min()) for k in range(3))


def decide_units(points: np.ndarray, units: str, *, largest_side: float | None = None) -> tuple[str, float, str]:
    """The unit of a file's coordinates and the factor to millimetres.

    Args:
        points: (N, 3) finite coordinates in file units.
        units: ``'auto'`` or a key of ``UNITS``.
        largest_side: ``extent(points)`` when the caller has it already (``load_scan`` gets it
            in its one pass over the points), else computed here.

    Returns:
        ``(units_in_file, scale_to_mm, reason)``.
    """
    if units != "auto":
        return units, UNITS[units], f"given: {units}"
    ext = extent(points) if largest_side is None else largest_side
    if ext < AUTO_METRES_BELOW:
        return "m", UNITS["m"], f"auto: largest extent {ext:.4g} (< {AUTO_METRES_BELOW:g}) -> metres"
    return "mm", 1.0, f"auto: largest extent {ext:.4g} (>= {AUTO_METRES_BELOW:g}) -> millimetres"
