"""No silent outliers: plausibility checks catch injected leakage, holes, outliers and wrong radii.

Known truth: synthetic scans; the faults are injected into the scan or the template the way they
happen (a crop region that is too small, a hole in the data, stray points, the wrong template).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from cpd_viewer.core.checks import LEAK_FAIL
from cpd_viewer.core.regions import Box
from cpd_viewer.descriptors import ArchGap, compute_descriptors, measure_arch_gap
from cpd_viewer.featuresets import FeatureSetError, feature_flags, feature_vector
from cpd_viewer.pipeline import run_pipeline
from cpd_viewer.scan import Scan
from cpd_viewer.synth import ScannerConfig, make_fastener, scan_fastener
from cpd_viewer.template import load_template
from cpd_viewer.types import invert_transform, transform_points


@pytest.fixture(scope="module")
def template():
    return load_template()


@pytest.fixture(scope="module")
def scan270():
    f = make_fastener(np.random.default_rng(21), fastener_id=21)
    return scan_fastener(f, 270, "tighten", np.random.default_rng(5), ScannerConfig(scale=0.5))


def _with_block_region(template, shrink_x: float):
    """The template with its insulation-block removal region shortened in x by ``shrink_x`` on each end."""
    regions = []
    for r in template.crop_boxes:
        if r.name == "insulation_block":
            lo, hi = r.min.copy(), r.max.copy()
            lo[0] += shrink_x
            hi[0] -= shrink_x
            r = Box(r.name, lo, hi)
        regions.append(r)
    return replace(template, crop_boxes=tuple(regions))


def _points_template(s) -> np.ndarray:
    return transform_points(invert_transform(s.truth.T_scan_template), s.scan.points)


def test_a_clean_scan_passes_every_check(template, scan270):
    res = run_pipeline(scan270.scan, template)
    assert res.ok and res.checks.diagnostics.status == "pass", res.checks.diagnostics.messages
    assert res.checks.leaked_points == 0 and res.checks.coverage > 0.8
    d = compute_descriptors(res, template)
    assert d.diagnostics.status == "pass", d.diagnostics.messages
    assert feature_flags("gap-plus", res, template) == ()
    assert abs(feature_vector("gap-plus", res, template)[0] - scan270.truth.arch_gap_mm) < 0.05


def test_a_crop_region_too_small_leaks_the_block_and_fails(template, scan270):
    """The block region 8 mm short at each end: block-top points become 'rod' points. Without the
    checks the arch gap would be measured on them (a bar radius below the block top)."""
    bad = _with_block_region(template, 8.0)
    res = run_pipeline(scan270.scan, bad)
    assert res.failed_stage == "checks", res.checks.diagnostics if res.checks else res.error
    assert res.checks.leak_fraction > LEAK_FAIL and res.checks.leaked_by_part["insulation_block"] > 0
    assert "leaked past the crop regions" in res.error
    with pytest.raises(FeatureSetError, match="checks failed"):
        feature_vector("gap-plus", res, bad)
    with pytest.raises(FeatureSetError, match="checks failed"):
        feature_vector("cpd", res, bad)


def test_a_small_leak_warns_and_the_gap_stays_right(template, scan270):
    """A region 3.5 mm short: a handful of block points leak. They are flagged, left out of the
    descriptors, and the gap is still the true one."""
    bad = _with_block_region(template, 3.5)
    res = run_pipeline(scan270.scan, bad)
    assert res.ok and res.checks.leaked_points > 0, res.checks.diagnostics
    assert res.checks.diagnostics.status == "warn"
    d = compute_descriptors(res, bad)
    assert d.n_leaked_excluded > 0 and d.diagnostics.status == "warn"
    assert abs(d.gap.gap_mm - scan270.truth.arch_gap_mm) < 0.05
    flags = feature_flags("gap-plus", res, bad)
    assert any("template parts" in f for f in flags)


def test_a_hole_over_the_arch_makes_the_gap_unmeasurable_not_wrong(template, scan270):
    p_t = _points_template(scan270)
    hole = (np.abs(p_t[:, 0]) < 40) & (p_t[:, 1] > 16) & (p_t[:, 1] < 42) & (p_t[:, 2] > 21)
    scan = Scan(scan270.scan.points[~hole])
    res = run_pipeline(scan, template)
    assert res.ok
    with pytest.raises(FeatureSetError, match="not measurable"):
        feature_vector("gap-plus", res, template)


@pytest.mark.parametrize("x_cut,status", [(-5.0, "warn"), (-20.0, "fail")])
def test_a_clip_partly_out_of_view_warns_then_fails_coverage(template, scan270, x_cut, status):
    p_t = _points_template(scan270)
    gone = (p_t[:, 0] > x_cut) & (p_t[:, 2] > 17)  # the clip beyond x_cut (not the bolt, below)
    keep = ~gone | (np.hypot(p_t[:, 0], p_t[:, 1]) < 30)
    res = run_pipeline(Scan(scan270.scan.points[keep]), template)
    assert res.checks is not None and res.checks.diagnostics.status == status, res.checks.diagnostics
    assert "of the clip's centerline was measured" in " ".join(res.checks.diagnostics.messages)
    assert (res.failed_stage == "checks") == (status == "fail")


def test_stray_outliers_around_the_clip_do_not_move_the_gap(template, scan270):
    rng = np.random.default_rng(3)
    p_t = _points_template(scan270)
    near_arch = p_t[(np.abs(p_t[:, 0]) < 16) & (p_t[:, 1] > 18) & (p_t[:, 1] < 40) & (p_t[:, 2] > 25)]
    stray = near_arch[rng.choice(len(near_arch), 300)] + rng.normal(0.0, 3.0, (300, 3))
    pts = np.vstack([scan270.scan.points, transform_points(scan270.truth.T_scan_template, stray)])
    res = run_pipeline(Scan(pts), template)
    assert res.ok
    g = feature_vector("gap-plus", res, template)[0]
    assert abs(g - scan270.truth.arch_gap_mm) < 0.06


def test_the_wrong_template_radius_is_caught(template, scan270):
    """A template for an 8 mm bar on a 6.5 mm clip: the measured radius says so; no gap-plus."""
    wrong = replace(template, rod_radius_mm=8.0)
    res = run_pipeline(scan270.scan, wrong)
    assert res.ok
    d = compute_descriptors(res, wrong)
    assert d.diagnostics.status == "fail" and "bar radius" in " ".join(d.diagnostics.messages)
    with pytest.raises(FeatureSetError, match="implausible: measured bar radius"):
        feature_vector("gap-plus", res, wrong)


def test_one_stray_bin_does_not_take_the_minimum():
    """The -12.7 mm case: a few block-top points leaked past a crop region become centerline
    points a bar radius below the block top; a bare minimum over the bins took them."""
    x = np.linspace(-14, 14, 400)
    arch = np.c_[x, np.full_like(x, 30.0), 20.0 + 6.5 + 1.0 + 0.002 * x**2]  # 1 mm gap at the apex
    stray = np.c_[np.full(8, 33.0), np.full(8, 30.0), np.full(8, 20.0 - 6.5)]
    block = np.c_[np.zeros(50), np.full(50, 30.0), np.full(50, 20.0)]
    clean = measure_arch_gap(arch, block, 6.5)
    dirty = measure_arch_gap(np.vstack([arch, stray]), block, 6.5)
    assert clean.gap_mm == pytest.approx(1.0, abs=0.01) and clean.n_outlier_bins == 0
    assert dirty.gap_mm == pytest.approx(1.0, abs=0.01) and dirty.n_outlier_bins == 1
    # next to the arch's own bins, a low bin is off its course and left out too
    beside = np.c_[np.full(8, 0.5), np.full(8, 30.0), np.full(8, 20.0 - 6.5)]
    g = measure_arch_gap(np.vstack([arch, beside]), block, 6.5)
    assert isinstance(g, ArchGap) and g.gap_mm > 0.9


def test_signed_distances_do_not_fold_points_above_the_bolt_top():
    from cpd_viewer.config import FeaturesConfig, PlaneConfig
    from cpd_viewer.core.features import cpd_features
    from cpd_viewer.core.plane import fit_plane_msac

    rng = np.random.default_rng(0)
    top = np.c_[rng.uniform(-10, 10, (500, 2)), np.zeros(500)]  # bolt top at z = 0 (scan frame, +z up)
    plane = fit_plane_msac(top, PlaneConfig(), up=(0.0, 0.0, 1.0))
    depth = np.r_[np.linspace(-3.0, -0.5, 18), np.linspace(0.5, 20.0, 82)]  # 18 % above the top
    cl = np.c_[np.zeros(100), np.zeros(100), -depth]
    f = cpd_features(cl, plane, FeaturesConfig(p=100))
    assert f.features[0] == pytest.approx(-3.0, abs=1e-6) and (f.features < 0).sum() == 18
    assert np.all(np.diff(f.features) >= 0)
    assert f.diagnostics.metrics["above_top_fraction"] == pytest.approx(0.18)
