"""Errors in the three units people use: states (1-7, the paper's RMSE), degrees, millimetres."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import numpy.typing as npt

STEP_DEG = 45.0
"""One tightness state is 45 degrees of bolt rotation."""
ANGLES_DEG = (0, 45, 90, 135, 180, 225, 270)
"""The seven labelled states."""


def angle_to_state(angle_deg: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """State 1..7 (continuous) from the bolt angle: 1 + angle / 45."""
    return 1.0 + np.asarray(angle_deg, dtype=np.float64) / STEP_DEG


def state_to_angle(state: npt.ArrayLike) -> npt.NDArray[np.float64]:
    return (np.asarray(state, dtype=np.float64) - 1.0) * STEP_DEG


def angle_to_travel_mm(angle_deg: npt.ArrayLike, pitch_mm: float) -> npt.NDArray[np.float64]:
    """Bolt travel (mm) = pitch * angle / 360."""
    return pitch_mm * np.asarray(angle_deg, dtype=np.float64) / 360.0


@dataclass(frozen=True)
class Metrics:
    n: int
    rmse_states: float
    rmse_deg: float
    rmse_mm: float
    mae_deg: float
    max_abs_deg: float
    bias_deg: float
    within_half_state: float
    """Fraction of predictions within 22.5 degrees (they round to the right state)."""

    def to_dict(self) -> dict:
        return asdict(self)


def compute_metrics(y_true_deg: npt.ArrayLike, y_pred_deg: npt.ArrayLike, *, pitch_mm: float = 3.0) -> Metrics:
    """RMSE etc. of angle predictions; the state RMSE is the degree RMSE / 45."""
    t = np.asarray(y_true_deg, dtype=np.float64)
    p = np.asarray(y_pred_deg, dtype=np.float64)
    if t.shape != p.shape or t.ndim != 1:
        raise ValueError(f"y_true and y_pred must be 1-D of equal length, got {t.shape} and {p.shape}")
    if len(t) == 0:
        nan = float("nan")
        return Metrics(0, nan, nan, nan, nan, nan, nan, nan)
    e = p - t
    rmse = float(np.sqrt(np.mean(e**2)))
    return Metrics(
        n=len(t),
        rmse_states=rmse / STEP_DEG,
        rmse_deg=rmse,
        rmse_mm=rmse * pitch_mm / 360.0,
        mae_deg=float(np.mean(np.abs(e))),
        max_abs_deg=float(np.max(np.abs(e))),
        bias_deg=float(np.mean(e)),
        within_half_state=float(np.mean(np.abs(e) < STEP_DEG / 2)),
    )
