"""Methods relative to the fastener's own reference scan, and the absolute bolt-top baseline.

Between fasteners the clip's free shape, preload and lever ratio vary; on one fastener they do
not. With a reference scan of the same fastener (its fully loose scan at installation, or any
scan of known state), the change since the reference measures the bolt travel almost directly:

=================  ==========================================================================
``top``            absolute: the bolt top's height above the base plate (fitted bolt-top plane
                   at the bolt axis, template frame). Travel, plus the head's, washer's and
                   clip's free heights, which vary between fasteners.
``rel-top``        the bolt top's height change since the reference: the bolt travel itself
                   (pitch x angle / 360) where the plate does not move.
``rel-gap``        the arch gap's change since the reference (``gap-plus``'s measurement): lever
                   ratio x travel.
``rel-profile``    the clip's height profile change since the reference (64 bins), ridge.
``rel-plus``       profile change + top change + gap change, ridge.
``cpd-ridge``      not relative: the paper's sorted distances (256 quantiles) through a plain
                   grouped-CV ridge, the comparator CPD's net must not lose to.
=================  ==========================================================================

The evaluation uses each fastener's first fully-loose tightening scan as its reference and
leaves that scan out of the scoring of these methods (``fastener_job``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cpd_viewer.evaluation.methods import GAP_TRAVEL_PER_MM, FeatureError, Method, cpd_profile, register_method
from cpd_viewer.evaluation.regressors import ridge_regressor, scalar_regressor

CPD_RIDGE_QUANTILES = 256


def bolt_top(result: Any) -> float:
    """The fitted bolt-top plane's height above the plate at the bolt axis (template frame, mm)."""
    from cpd_viewer.pipeline import bolt_top_height

    top = bolt_top_height(result.registration.T_scan_template, result.plane)
    if not np.isfinite(top):
        raise FeatureError("the bolt top's height is not measurable")
    return float(top)


def _descriptors(result: Any, template: Any) -> Any:
    from cpd_viewer.featuresets import FeatureSetError
    from cpd_viewer.featuresets import _descriptors as fs_descriptors

    try:
        return fs_descriptors(result, template)
    except FeatureSetError as err:
        raise FeatureError(str(err)) from err


def _gap(result: Any, template: Any) -> float:
    d = _descriptors(result, template)
    if not np.isfinite(d.gap.gap_mm):
        raise FeatureError(f"arch gap not measurable ({d.gap.n_arch_points} arch, {d.gap.n_block_points} block points)")
    return float(d.gap.gap_mm)


def _profile(result: Any, template: Any) -> np.ndarray:
    from cpd_viewer.featuresets import FeatureSetError, fill_along

    try:
        return fill_along(_descriptors(result, template).profile)
    except FeatureSetError as err:
        raise FeatureError(str(err)) from err


def reference_numbers(result: Any, template: Any) -> dict[str, Any]:
    """What the relative methods keep of a reference scan: its top, gap and profile (those that
    are measurable; a missing one fails only the methods that need it)."""
    out: dict[str, Any] = {"top": bolt_top(result)}
    for key, fn in (("gap", _gap), ("profile", _profile)):
        try:
            out[key] = fn(result, template)
        except FeatureError as err:
            out[key] = err
    return out


def _ref(reference: dict[str, Any], key: str) -> Any:
    v = reference[key]
    if isinstance(v, FeatureError):
        raise FeatureError(f"reference scan: {v}")
    return v


def top_feature(result: Any, reference: Any, template: Any) -> np.ndarray:
    """[bolt-top height above the plate, mm]."""
    return np.array([bolt_top(result)])


def rel_top_feature(result: Any, reference: dict[str, Any], template: Any) -> np.ndarray:
    """[bolt-top height - the reference's, mm]."""
    return np.array([bolt_top(result) - _ref(reference, "top")])


def rel_gap_feature(result: Any, reference: dict[str, Any], template: Any) -> np.ndarray:
    """[arch gap - the reference's, mm]."""
    return np.array([_gap(result, template) - _ref(reference, "gap")])


def rel_profile_feature(result: Any, reference: dict[str, Any], template: Any) -> np.ndarray:
    """Profile - the reference's (64 bins, mm)."""
    return _profile(result, template) - _ref(reference, "profile")


def rel_plus_feature(result: Any, reference: dict[str, Any], template: Any) -> np.ndarray:
    """Profile change, then top change and gap change (mm)."""
    return np.r_[
        rel_profile_feature(result, reference, template),
        rel_top_feature(result, reference, template),
        rel_gap_feature(result, reference, template),
    ]


def cpd_quantiles(profile: np.ndarray, cfg: Any) -> np.ndarray:
    """``cpd-ridge``'s input: the cached sorted profile at ``CPD_RIDGE_QUANTILES`` quantiles."""
    from cpd_viewer.core.features import resample_sorted

    return resample_sorted(profile, CPD_RIDGE_QUANTILES)


def _register() -> None:
    register_method(
        Method(
            name="top",
            feature=top_feature,
            regressor=scalar_regressor,
            needs="plane",
            version="1",
            prior_travel_per_unit=-1.0,
            prior_spread=0.05,
            description="absolute: the bolt top's height above the base plate (mm)",
        )
    )
    register_method(
        Method(
            name="rel-top",
            feature=rel_top_feature,
            reference=reference_numbers,
            regressor=scalar_regressor,
            needs="plane",
            version="1",
            prior_travel_per_unit=-1.0,
            prior_spread=0.05,
            description="the bolt top's height change since the fastener's reference scan",
        )
    )
    register_method(
        Method(
            name="rel-gap",
            feature=rel_gap_feature,
            reference=reference_numbers,
            regressor=scalar_regressor,
            needs="features",
            version="1",
            uses_descriptors=True,
            prior_travel_per_unit=GAP_TRAVEL_PER_MM,
            description="the arch gap's change since the reference (measured bar radius)",
        )
    )
    register_method(
        Method(
            name="rel-profile",
            feature=rel_profile_feature,
            reference=reference_numbers,
            regressor=ridge_regressor,
            needs="features",
            version="1",
            uses_descriptors=True,
            description="the clip's height profile change since the reference (64 bins), ridge",
        )
    )
    register_method(
        Method(
            name="rel-plus",
            feature=rel_plus_feature,
            reference=reference_numbers,
            regressor=ridge_regressor,
            needs="features",
            version="1",
            uses_descriptors=True,
            description="profile + top + gap changes since the reference, ridge",
        )
    )
    register_method(
        Method(
            name="cpd-ridge",
            feature=cpd_profile,
            derive=cpd_quantiles,
            regressor=ridge_regressor,
            needs="features",
            version="1",
            description=f"the paper's sorted distances ({CPD_RIDGE_QUANTILES} quantiles), plain grouped-CV ridge",
        )
    )


_register()

RELATIVE_METHODS = ("rel-top", "rel-gap", "rel-profile", "rel-plus")

__all__ = ["RELATIVE_METHODS", "bolt_top", "reference_numbers"]
