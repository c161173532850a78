"""Stage 7, CPD features: centerline-to-bolt-top distances, sorted ascending, resampled to p.

Sorting makes the vector independent of point order (the paper's "disorder and displacement
invariance"); resampling the sorted profile at p evenly spaced quantiles (linear interpolation)
makes its length independent of how many centerline points a scan produced, deterministically.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cpd_viewer.config import FeaturesConfig
from cpd_viewer.core.diagnostics import Diagnostics, DiagnosticsBuilder
from cpd_viewer.core.plane import PlaneResult
from cpd_viewer.types import Points


@dataclass(frozen=True)
class FeaturesResult:
    features: npt.NDArray[np.float64]
    """(p,) sorted projection distances (mm), resampled."""
    distances: npt.NDArray[np.float64]
    """(C,) distance of each centerline point to the plane (mm), in centerline order."""
    n_centerline: int
    p: int
    diagnostics: Diagnostics


def resample_sorted(values: npt.NDArray[np.float64], p: int) -> npt.NDArray[np.float64]:
    """Sort ``values`` and sample the sorted profile at p evenly spaced ranks (linear interp)."""
    s = np.sort(values)
    if len(s) == 1:
        return np.full(p, s[0])
    pos = np.linspace(0.0, len(s) - 1.0, p)
    return np.interp(pos, np.arange(len(s)), s)


def cpd_features(centerline: Points, plane: PlaneResult, cfg: FeaturesConfig) -> FeaturesResult:
    """The paper's feature vector: |distance| of centerline points to the bolt-top plane (eq. 8)."""
    diag = DiagnosticsBuilder("features")
    if len(centerline) < 2:
        diag.fail(f"only {len(centerline)} centerline points")
        return FeaturesResult(np.zeros(0), np.zeros(0), len(centerline), cfg.p, diag.build())
    dist = np.abs(plane.signed_distance(centerline))
    feats = resample_sorted(dist, cfg.p)
    diag.metric(n_centerline=len(centerline), p=cfg.p, min_mm=float(feats[0]), median_mm=float(np.median(feats)),
                max_mm=float(feats[-1]))
    if len(centerline) < cfg.p // 4:
        diag.warn(f"{len(centerline)} centerline points resampled up to p={cfg.p}")
    above = float((plane.signed_distance(centerline) > 0).mean())
    if above > 0.01:
        diag.warn(f"{above:.1%} of centerline points lie above the bolt-top plane")
    return FeaturesResult(feats, dist, len(centerline), cfg.p, diag.build())
