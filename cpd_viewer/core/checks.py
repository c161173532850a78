"""Stage 8, plausibility checks: is what the stages measured physically possible for this fastener?

A stage can pass on its own terms and still hand on a value that no fastener of this type can
have: a few block-top points that leaked past a crop region, a plane fitted to the washer, a clip
half out of view. Every check here compares a measured quantity with limits derived from the
*template* (its parts, its nominal clip centerline, its thread pitch and angle range), and turns
into warn or fail with the reason. A failed check fails the pipeline (``failed_stage='checks'``):
its feature vector is never fed to a model, and the app's "a stage failed" filter finds the scan.

Checks (template frame, mm):

* **leakage**: rod points (after the crops) within ``LEAK_MM`` of a template part's surface
  (insulation block, base plate, bolt top/washer as far as it can sink): a clip surface point is
  never that close to them (its visible points are at least a bar radius above the block and the
  plate), so such points are parts that the crop regions let through. Fail above 1 % of the rod
  points, warn above 0.1 %.
* **points per region**: a removal region that removed nothing is misplaced (warn).
* **coverage**: the fraction of the template's nominal clip centerline that has measured
  centerline points near it (the rest is hidden under the washer, cropped, or out of view).
  Warn below 65 %, fail below 45 % (relative to the template's own visible fraction).
* **bolt top**: the fitted bolt-top plane's height above the plate, at the bolt axis: between the
  template's top minus the full travel and the template's top, with the tolerance ``TOP_TOL_MM``.
* **above the top**: the fraction of centerline points above the bolt-top plane, against the
  template's nominal clip (warn when it is more than 5 points of percentage beyond it).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from cpd_viewer.core import kernels
from cpd_viewer.core.diagnostics import Diagnostics, DiagnosticsBuilder
from cpd_viewer.core.geometry import to_frame
from cpd_viewer.types import Points, Transform

LEAK_MM = 1.5
"""A rod point closer than this to a template part's surface is a leaked part point (mm)."""

LEAK_FAIL = 0.01
LEAK_WARN = 0.001
"""Leaked fraction of the rod points that fails / warns."""

COVERAGE_WARN = 0.65
COVERAGE_FAIL = 0.45
"""Measured / expected fraction of the nominal clip centerline below which the check warns / fails."""

COVERAGE_NEAR_MM = 4.0
"""A nominal centerline sample counts as seen with a measured centerline point within this (mm)."""

TOP_TOL_MM = 2.5
"""Bolt-top height tolerance beyond the template's range (mm): head height, washer, clip free height."""


@dataclass(frozen=True)
class Limits:
    """What a template allows (built by ``pipeline.plausibility_limits`` from a ``Template``)."""

    part_points: dict[str, Points]
    """Fixed parts' surface points (template frame) for the leakage check; the 'bolt' entry
    may sink by up to ``travel_mm``."""
    travel_mm: float
    """Bolt travel over the angle range (mm)."""
    bolt_top_z_mm: float | None
    """Height of the template bolt's top (the fully loose position), or None."""
    nominal_centerline: Points | None
    """(M, 3) the template's nominal clip centerline, or None."""
    expected_coverage: float = 1.0
    """Fraction of the nominal centerline a scan of the nominal fastener covers."""
    expected_above_top: float = 0.0
    """Fraction of the nominal centerline above the bolt top."""
    trees: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)
    """KD-trees of ``part_points`` and the nominal centerline (built once)."""

    def tree(self, name: str) -> cKDTree:
        t = self.trees.get(name)
        if t is None:
            pts = self.nominal_centerline if name == "_centerline" else self.part_points[name]
            t = self.trees[name] = cKDTree(pts)
        return t


@dataclass(frozen=True)
class ChecksResult:
    """The plausibility checks of one pipeline run."""

    leaked_points: int
    """Rod points within ``LEAK_MM`` of a template part (0 on a clean crop)."""
    leaked_by_part: dict[str, int]
    leak_fraction: float
    coverage: float
    """Fraction of the nominal clip centerline with measured centerline points near it."""
    bolt_top_z_mm: float
    """Fitted bolt-top plane height above the plate at the bolt axis (template frame)."""
    above_top_fraction: float
    leak_index: npt.NDArray[np.int64]
    """Indices (into the rod points) of the leaked points, for drawing."""
    diagnostics: Diagnostics


def leaked(rod_t: Points, limits: Limits, distance_mm: float = LEAK_MM) -> dict[str, npt.NDArray[np.int64]]:
    """Indices of template-frame rod points within ``distance_mm`` of each part's surface
    (the bolt's part anywhere between its template height and ``travel_mm`` below it)."""
    out: dict[str, npt.NDArray[np.int64]] = {}
    for name, pts in limits.part_points.items():
        if len(pts) == 0:
            continue
        sink = limits.travel_mm if name == "bolt" else 0.0
        lo = pts.min(axis=0) - distance_mm - np.array([0.0, 0.0, sink])
        hi = pts.max(axis=0) + distance_mm
        cand = np.flatnonzero(np.all((rod_t >= lo) & (rod_t <= hi), axis=1))
        if not len(cand):
            out[name] = cand
            continue
        q = rod_t[cand]
        hit = np.zeros(len(cand), bool)
        # the bolt sinks with the angle: test it at its template height and down to the full travel
        shifts = np.linspace(0.0, sink, max(2, int(np.ceil(sink / distance_mm)) + 1)) if sink > 0 else [0.0]
        tree = limits.tree(name)
        for dz in shifts:
            d, _ = tree.query(q + np.array([0.0, 0.0, dz]), k=1, distance_upper_bound=distance_mm)
            hit |= np.isfinite(d)
        out[name] = cand[hit]
    return out


def centerline_coverage(centerline_t: Points, limits: Limits) -> float:
    """Fraction of the nominal clip centerline samples with a measured point within
    ``COVERAGE_NEAR_MM`` (1.0 without a nominal centerline)."""
    if limits.nominal_centerline is None or len(limits.nominal_centerline) == 0:
        return 1.0
    if len(centerline_t) == 0:
        return 0.0
    near = kernels.count_within(
        np.ascontiguousarray(limits.nominal_centerline, np.float64),
        np.ascontiguousarray(centerline_t, np.float64),
        float(COVERAGE_NEAR_MM),
    )  # cKDTree's answer without building a tree of the centerline every scan
    return float(near / len(limits.nominal_centerline))


def check_plausibility(
    rod_points: Points,
    centerline_points: Points,
    T_scan_template: Transform,
    bolt_top_z_mm: float,
    above_top_fraction: float,
    removed: dict[str, int],
    limits: Limits,
) -> ChecksResult:
    """The checks of the module docstring on one run's results.

    Args:
        rod_points: (R, 3) rod points after the crops (scan frame).
        centerline_points: (C, 3) centerline points (scan frame).
        T_scan_template: the registered pose.
        bolt_top_z_mm: the fitted bolt-top plane's height at the axis (template frame).
        above_top_fraction: fraction of centerline points above that plane.
        removed: points each removal region removed (the crop stage's ``removed``).
        limits: the template's limits.
    """
    diag = DiagnosticsBuilder("checks")
    rod_t = to_frame(T_scan_template, rod_points)
    leaks = leaked(rod_t, limits)
    by_part = {k: int(len(v)) for k, v in leaks.items()}
    idx = np.unique(np.concatenate([v for v in leaks.values()])) if leaks else np.zeros(0, np.int64)
    frac = len(idx) / max(len(rod_points), 1)
    cov_raw = centerline_coverage(to_frame(T_scan_template, centerline_points), limits)
    cov = cov_raw / max(limits.expected_coverage, 1e-6)
    diag.metric(
        leaked_points=int(len(idx)),
        leaked_by_part=by_part,
        leak_fraction=frac,
        coverage=cov_raw,
        coverage_vs_template=cov,
        bolt_top_z_mm=bolt_top_z_mm,
        above_top_fraction=above_top_fraction,
    )
    if frac > LEAK_FAIL:
        worst = max(by_part, key=by_part.get)  # type: ignore[arg-type]
        diag.fail(
            f"{len(idx)} rod points ({frac:.1%}) lie on template parts (mostly {worst}): they leaked past "
            "the crop regions; the gap and distances would measure them"
        )
    elif frac > LEAK_WARN:
        diag.warn(
            f"{len(idx)} rod points ({frac:.2%}) lie within {LEAK_MM} mm of template parts "
            f"({', '.join(f'{k} {v}' for k, v in by_part.items() if v)})"
        )
    empty = [k for k, v in removed.items() if v == 0]
    if empty:
        diag.warn(f"removal region{'s' if len(empty) > 1 else ''} {', '.join(empty)} removed no points (misplaced?)")
    if cov < COVERAGE_FAIL:
        diag.fail(
            f"only {cov_raw:.0%} of the clip's centerline was measured ({cov:.0%} of what the template "
            "sees): clip out of view, occluded or missing"
        )
    elif cov < COVERAGE_WARN:
        diag.warn(f"only {cov_raw:.0%} of the clip's centerline was measured ({cov:.0%} of what the template sees)")
    if limits.bolt_top_z_mm is not None and np.isfinite(bolt_top_z_mm):
        lo = limits.bolt_top_z_mm - limits.travel_mm - TOP_TOL_MM
        hi = limits.bolt_top_z_mm + TOP_TOL_MM
        if not lo <= bolt_top_z_mm <= hi:
            diag.fail(
                f"the bolt top is {bolt_top_z_mm:.2f} mm above the plate; this fastener's lies between "
                f"{lo:.2f} and {hi:.2f} mm (plane fitted to another surface?)"
            )
    elif limits.bolt_top_z_mm is not None:
        diag.fail("the bolt top's height is not measurable")
    if above_top_fraction > limits.expected_above_top + 0.05:
        diag.warn(
            f"{above_top_fraction:.1%} of the centerline lies above the bolt top (the template's clip: "
            f"{limits.expected_above_top:.1%})"
        )
    return ChecksResult(
        int(len(idx)),
        by_part,
        float(frac),
        float(cov_raw),
        float(bolt_top_z_mm),
        float(above_top_fraction),
        idx.astype(np.int64),
        diag.build(),
    )
