"""Stage 7, CPD features: centerline-to-bolt-top distances, sorted ascending, resampled to p.

The distance keeps its sign: the depth of each centerline point below the bolt-top plane along
the plane's normal, which points up the bolt axis (positive below the top, negative above it).
The paper's eq. 8 is signed too; an absolute value would fold the points of a clip that rises
above the bolt top (18 % of the centerline on some fastener types) onto those below it. On a
clip entirely below the top (the WJ-8) the two are identical.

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
    """(p,) sorted signed projection distances (mm, positive below the bolt top), resampled."""
    distances: npt.NDArray[np.float64]
    """(C,) signed depth of each centerline point below the bolt-top plane (mm; negative above
    it), in centerline order."""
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
    """The paper's feature vector: the signed distance of centerline points to the bolt-top plane
    (eq. 8), as depth below the top (positive below), sorted and resampled to ``cfg.p``."""
    diag = DiagnosticsBuilder("features")
    if len(centerline) < 2:
        diag.fail(f"only {len(centerline)} centerline points")
        return FeaturesResult(np.zeros(0), np.zeros(0), len(centerline), cfg.p, diag.build())
    dist = -plane.signed_distance(centerline)  # the normal points up the bolt axis: depth below the top
    feats = resample_sorted(dist, cfg.p)
    diag.metric(
        n_centerline=len(centerline),
        p=cfg.p,
        min_mm=float(feats[0]),
        median_mm=float(np.median(feats)),
        max_mm=float(feats[-1]),
    )
    if len(centerline) < cfg.p // 4:
        diag.warn(f"{len(centerline)} centerline points resampled up to p={cfg.p}")
    above = float((dist < 0).mean())
    diag.metric(above_top_fraction=above)
    return FeaturesResult(feats, dist, len(centerline), cfg.p, diag.build())
