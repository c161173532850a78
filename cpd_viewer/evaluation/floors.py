"""Floors: each feature measured perfectly, from the synthetic truth, through the same regression.

A method's error has two parts: how well it measures its feature, and how well that feature
determines the bolt angle in this world (the clip's free shape, lever ratio, preload, residual
gap and hysteresis differ between fasteners; the setting error of every state is +-2.25 degrees).
A *floor* method is the second part alone: its feature is computed from the synthetic scanner's
truth (the true deformed centerline, the true bolt top, the true arch gap), then fitted and scored
exactly as the measured method. A measured method close to its floor measures its feature well;
a floor far above zero says the feature itself cannot do better in this world.

=====================  ========================================  ===============================
floor                  perfect measurement of                    floor of
=====================  ========================================  ===============================
``truth-gap``          the arch gap                              ``gap``, ``gap-plus``
``truth-top``          the bolt top's height above the plate     ``top``
``truth-cpd``          the sorted depths of the seen centerline  ``cpd``, ``cpd-ridge``
``truth-profile``      the centerline's height profile           ``profile``
``truth-cpd-plus``     CPD quantiles + profile + gap + top + r   ``cpd-plus``
``truth-rel-top``      the bolt top's change since the reference ``rel-top``
``truth-rel-gap``      the arch gap's change since the reference ``rel-gap``
``truth-rel-profile``  the profile's change since the reference  ``rel-profile``, ``rel-plus``
``truth-centerline-icp`` centerline ICP of the true centerlines  ``centerline-icp``
=====================  ========================================  ===============================

"The seen centerline": the true centerline samples a scan can show, i.e. outside every removal
region of the template and not under the bolt region's footprint (hidden by the washer/head).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cpd_viewer.evaluation.methods import GAP_TRAVEL_PER_MM, FeatureError, Method, register_method
from cpd_viewer.evaluation.regressors import net_regressor, ridge_regressor, scalar_regressor

FLOOR_OF: dict[str, str] = {
    "gap": "truth-gap",
    "gap-plus": "truth-gap",
    "top": "truth-top",
    "cpd": "truth-cpd",
    "cpd-ridge": "truth-cpd",
    "profile": "truth-profile",
    "cpd-plus": "truth-cpd-plus",
    "rel-top": "truth-rel-top",
    "rel-gap": "truth-rel-gap",
    "rel-profile": "truth-rel-profile",
    "rel-plus": "truth-rel-profile",
    "centerline-icp": "truth-centerline-icp",
}
"""Measured method -> its floor method (``icp`` has none: a raw-cloud RMSE has no noise-free twin
that means anything else)."""


def seen_centerline(truth: Any, template: Any) -> np.ndarray:
    """(M, 3) the true centerline samples a scan can show (template frame): outside the template's
    removal regions and outside the xy footprint of its bolt region (under the washer/head)."""
    from cpd_viewer.core.regions import Cylinder

    c = np.asarray(truth.centerline_template, dtype=np.float64)
    keep = template.roi.contains(c)
    for r in template.crop_boxes:
        keep &= ~r.contains(c)
        if isinstance(r, Cylinder) and r.name == "bolt":
            keep &= np.hypot(c[:, 0] - r.center[0], c[:, 1] - r.center[1]) > r.radius
        elif r.name == "bolt":  # box staircases (older templates): their bounding disk
            half = 0.5 * float(np.max(r.max[:2] - r.min[:2]))
            keep &= np.hypot(c[:, 0], c[:, 1]) > half
    if keep.sum() < 20:
        raise FeatureError(f"only {int(keep.sum())} true centerline samples are visible")
    return c[keep]


def _depths(truth: Any, template: Any) -> np.ndarray:
    c = seen_centerline(truth, template)
    return np.sort(float(truth.bolt_top_z_template) - c[:, 2])


def _profile(truth: Any, template: Any) -> np.ndarray:
    from cpd_viewer.descriptors import clip_profile
    from cpd_viewer.featuresets import N_BINS, FeatureSetError, fill_along

    nominal = template.parts.get("rod_centerline")
    if nominal is None or len(nominal) < 2:
        raise FeatureError(f"template {template.name} has no nominal clip centerline")
    prof, _ = clip_profile(seen_centerline(truth, template), np.asarray(nominal, float), n_bins=N_BINS)
    try:
        return fill_along(prof)
    except FeatureSetError as err:
        raise FeatureError(str(err)) from err


def truth_gap(truth: Any, reference: Any, template: Any) -> np.ndarray:
    """[true arch gap mm]."""
    return np.array([float(truth.arch_gap_mm)])


def truth_top(truth: Any, reference: Any, template: Any) -> np.ndarray:
    """[true bolt-top height above the plate mm]."""
    return np.array([float(truth.bolt_top_z_template)])


def truth_cpd(truth: Any, reference: Any, template: Any) -> np.ndarray:
    """The whole sorted depth profile of the seen true centerline below the true bolt top
    (resampled to p by the ``cpd`` method's ``derive``)."""
    return _depths(truth, template)


def truth_profile(truth: Any, reference: Any, template: Any) -> np.ndarray:
    """The true height profile along the clip (the ``profile`` feature's bins)."""
    return _profile(truth, template)


def truth_cpd_plus(truth: Any, reference: Any, template: Any) -> np.ndarray:
    """``cpd-plus``'s vector from the truth: 64 depth quantiles, profile, gap, top, bar radius."""
    from cpd_viewer.core.features import resample_sorted

    return np.r_[
        resample_sorted(_depths(truth, template), 64),
        _profile(truth, template),
        float(truth.arch_gap_mm),
        float(truth.bolt_top_z_template),
        float(truth.rod_radius_mm),
    ]


def _ref_numbers(truth: Any, template: Any) -> dict[str, Any]:
    return {
        "top": float(truth.bolt_top_z_template),
        "gap": float(truth.arch_gap_mm),
        "profile": _profile(truth, template),
    }


def truth_rel_top(truth: Any, reference: dict[str, Any], template: Any) -> np.ndarray:
    """[true bolt-top height - the reference's, mm] (the bolt travel since the reference)."""
    return np.array([float(truth.bolt_top_z_template) - reference["top"]])


def truth_rel_gap(truth: Any, reference: dict[str, Any], template: Any) -> np.ndarray:
    """[true arch gap - the reference's, mm]."""
    return np.array([float(truth.arch_gap_mm) - reference["gap"]])


def truth_rel_profile(truth: Any, reference: dict[str, Any], template: Any) -> np.ndarray:
    """True profile - the reference's, then the changes of top and gap."""
    return np.r_[
        _profile(truth, template) - reference["profile"],
        float(truth.bolt_top_z_template) - reference["top"],
        float(truth.arch_gap_mm) - reference["gap"],
    ]


def truth_centerline_reference(truth: Any, template: Any) -> Any:
    from cpd_viewer.core.geometry import voxel_downsample
    from cpd_viewer.evaluation.methods import CENTERLINE_VOXEL_MM, icp_target

    return icp_target(voxel_downsample(seen_centerline(truth, template), CENTERLINE_VOXEL_MM)[0])


def truth_centerline_icp(truth: Any, reference: Any, template: Any) -> np.ndarray:
    """[RMSE, fitness] of ICP of the seen true centerline onto the reference's."""
    from cpd_viewer.core.geometry import voxel_downsample
    from cpd_viewer.evaluation.methods import CENTERLINE_VOXEL_MM, icp_rmse_fitness

    return icp_rmse_fitness(voxel_downsample(seen_centerline(truth, template), CENTERLINE_VOXEL_MM)[0], reference)


def _register() -> None:
    from functools import partial

    from cpd_viewer.evaluation.methods import cpd_resample

    floor = partial(Method, truth=True, needs="preprocess", version="1")  # what every floor shares
    register_method(
        floor(
            name="truth-gap",
            feature=truth_gap,
            regressor=scalar_regressor,
            prior_travel_per_unit=GAP_TRAVEL_PER_MM,
            description="floor: the true arch gap",
        )
    )
    register_method(
        floor(
            name="truth-top",
            feature=truth_top,
            regressor=scalar_regressor,
            prior_travel_per_unit=-1.0,
            prior_spread=0.05,
            description="floor: the true bolt-top height above the plate",
        )
    )
    register_method(
        floor(
            name="truth-cpd",
            feature=truth_cpd,
            derive=cpd_resample,
            regressor=net_regressor,
            description="floor: sorted depths of the seen true centerline below the true bolt top",
        )
    )
    register_method(
        floor(
            name="truth-profile",
            feature=truth_profile,
            regressor=ridge_regressor,
            description="floor: the true centerline height profile",
        )
    )
    register_method(
        floor(
            name="truth-cpd-plus",
            feature=truth_cpd_plus,
            regressor=ridge_regressor,
            description="floor: cpd-plus from the truth",
        )
    )
    register_method(
        floor(
            name="truth-rel-top",
            feature=truth_rel_top,
            reference=_ref_numbers,
            prior_travel_per_unit=-1.0,
            prior_spread=0.05,
            regressor=scalar_regressor,
            description="floor: the true bolt travel since the reference",
        )
    )
    register_method(
        floor(
            name="truth-rel-gap",
            feature=truth_rel_gap,
            reference=_ref_numbers,
            prior_travel_per_unit=GAP_TRAVEL_PER_MM,
            regressor=scalar_regressor,
            description="floor: the true arch gap change",
        )
    )
    register_method(
        floor(
            name="truth-rel-profile",
            feature=truth_rel_profile,
            reference=_ref_numbers,
            regressor=ridge_regressor,
            description="floor: the true profile change (+ top, gap)",
        )
    )
    register_method(
        floor(
            name="truth-centerline-icp",
            feature=truth_centerline_icp,
            reference=truth_centerline_reference,
            regressor=scalar_regressor,
            description="floor: centerline ICP of the true centerlines",
        )
    )


_register()

__all__ = ["FLOOR_OF", "seen_centerline"]
