"""Descriptors beyond the paper, against known truth (analytic tubes, synthetic scans)."""

from __future__ import annotations

import numpy as np
import pytest

from cpd_viewer.config import NormalsConfig
from cpd_viewer.core import estimate_normals
from cpd_viewer.core.geometry import voxel_downsample
from cpd_viewer.descriptors import clip_profile, compute_descriptors, estimate_rod_radius, measure_arch_gap

from .shapes import arc_tube


@pytest.mark.parametrize("radius", [6.4, 6.5, 6.6])
def test_rod_radius_from_circle_fits_on_a_tube(rng, radius):
    pts, _, _ = arc_tube(rng, radius=radius)
    pts, _ = voxel_downsample(pts, 0.5)
    n = estimate_normals(pts, NormalsConfig(k=16)).normals
    est = estimate_rod_radius(pts, n)
    assert abs(est.radius_mm - radius) < 0.03, est
    assert est.n_pieces > 100


def test_arch_gap_on_a_synthetic_arch():
    # An arch over a block top at z = 20: centerline dips to 28.5 at x = 0; bar radius 6.5 -> gap 2.0.
    x = np.linspace(-40, 40, 400)
    cl = np.c_[x, np.full_like(x, 30.0), 28.5 + 0.002 * x**2]
    block = np.c_[np.random.default_rng(0).uniform(-40, 40, (500, 2)), np.full(500, 20.0)]
    g = measure_arch_gap(cl, block, 6.5)
    assert g.gap_mm == pytest.approx(2.0, abs=0.01)
    assert measure_arch_gap(cl[:3], block, 6.5).gap_mm != measure_arch_gap(cl[:3], block, 6.5).gap_mm  # NaN


def test_clip_profile_bins_follow_the_nominal_polyline():
    s = np.linspace(0, 100, 201)
    nominal = np.c_[s, np.zeros_like(s), np.zeros_like(s)]
    cl = np.c_[s, np.zeros_like(s), 0.05 * s]  # height rises along the clip (within 8 mm of it)
    prof, cnt = clip_profile(cl, nominal, n_bins=10, min_count=3)
    assert np.all(np.diff(prof) > 0) and cnt.sum() == len(cl)
    holed = cl[(s < 40) | (s > 60)]
    prof2, _ = clip_profile(holed, nominal, n_bins=10, min_count=3)
    assert np.isnan(prof2[4:6]).all() and np.isfinite(prof2[:4]).all()


def test_clip_profile_and_rod_radius_equal_their_kdtree_versions(rng):
    """The grid searches give cKDTree's neighbours, so the values are the same bit for bit."""
    from scipy.spatial import cKDTree

    from cpd_viewer import descriptors
    from cpd_viewer.core import kernels

    pts, _, _ = arc_tube(rng, radius=6.5)
    pts, _ = voxel_downsample(pts, 0.5)
    n = estimate_normals(pts, NormalsConfig(k=16)).normals
    s = np.linspace(0, 120, 121)
    nominal = np.c_[s, 10 * np.sin(s / 20), np.zeros_like(s)]
    cl = nominal[rng.integers(0, len(s), 3000)] + rng.normal(0, 3.0, (3000, 3))  # some beyond 8 mm

    def tree_knn_at(points, q, k):
        return cKDTree(points).query(points[q], k=k)[1]

    class TreeKernels:
        @staticmethod
        def nearest_within(q, tree_points, h, max_dist):
            return cKDTree(tree_points).query(q)

        def __getattr__(self, name):
            return getattr(kernels, name)

    ours = estimate_rod_radius(pts, n), clip_profile(cl, nominal)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(descriptors, "knn_at", tree_knn_at)
        mp.setattr(descriptors, "kernels", TreeKernels())
        ref = estimate_rod_radius(pts, n), clip_profile(cl, nominal)
    assert ours[0] == ref[0]
    np.testing.assert_array_equal(ours[1][0], ref[1][0])
    np.testing.assert_array_equal(ours[1][1], ref[1][1])
    assert 0 < ours[1][1].sum() < len(cl)  # points beyond max_offset_mm are left out in both


@pytest.mark.slow
def test_descriptors_on_synthetic_scans_track_truth():
    from cpd_viewer.pipeline import run_pipeline
    from cpd_viewer.synth import ScannerConfig, make_fastener, scan_fastener
    from cpd_viewer.template import load_template

    tpl = load_template()
    f = make_fastener(np.random.default_rng(3), fastener_id=3)
    gaps, truth = [], []
    for angle in (0, 135, 270):
        s = scan_fastener(f, angle, "tighten", np.random.default_rng(angle), ScannerConfig(scale=0.35))
        res = run_pipeline(s.scan, tpl)
        assert res.ok, res.error
        d = compute_descriptors(res, tpl)
        assert abs(d.radius.radius_mm - s.truth.rod_radius_mm) < 0.05
        assert abs(d.bolt_top_z_mm - s.truth.bolt_top_z_template) < 0.1
        gaps.append(d.gap.gap_mm)
        truth.append(s.truth.arch_gap_mm)
        assert np.isfinite(d.profile).mean() > 0.8
    assert np.max(np.abs(np.array(gaps) - np.array(truth))) < 0.08, (gaps, truth)
    assert gaps[0] > gaps[1] > gaps[2]


def test_descriptors_of_the_same_result_are_computed_once():
    from dataclasses import replace

    from cpd_viewer.pipeline import run_pipeline
    from cpd_viewer.synth import ScannerConfig, make_fastener, scan_fastener
    from cpd_viewer.template import load_template

    tpl = load_template()
    s = scan_fastener(
        make_fastener(np.random.default_rng(5), fastener_id=5),
        90,
        "tighten",
        np.random.default_rng(5),
        ScannerConfig(scale=0.3),
    )
    res = run_pipeline(s.scan, tpl)
    d = compute_descriptors(res, tpl)
    assert compute_descriptors(res, tpl) is d  # the feature sets of one scan share it
    assert (
        compute_descriptors(res, tpl, n_bins=32) is not d
        and len(compute_descriptors(res, tpl, n_bins=32).profile) == 32
    )
    other = replace(res)  # an equal but different result object is computed afresh, with the same answer
    d2 = compute_descriptors(other, tpl)
    assert d2 is not d and d2.gap.gap_mm == d.gap.gap_mm
