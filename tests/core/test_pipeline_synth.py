"""The whole pipeline on synthetic scans: the crop keeps the rod, re-runs equal fresh runs."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from cpd_viewer.config import PipelineConfig
from cpd_viewer.pipeline import run_pipeline
from cpd_viewer.synth import PART_ID, ScannerConfig, make_fastener, scan_fastener
from cpd_viewer.template import load_template


@pytest.fixture(scope="module")
def template():
    return load_template()


@pytest.fixture(scope="module")
def runs(template):
    out = []
    for fid, angle in ((0, 0), (1, 135), (2, 270)):
        fa = make_fastener(np.random.default_rng(fid), fastener_id=fid)
        s = scan_fastener(fa, angle, "tighten", np.random.default_rng(40 + fid), ScannerConfig(scale=0.5))
        out.append((s, run_pipeline(s.scan, template)))
    return out


def test_crop_keeps_the_rod_and_only_the_rod(runs):
    for s, r in runs:
        assert r.ok, r.error
        lab = s.truth.point_labels(s.scan)
        valid = ~s.truth.point_outliers(s.scan)
        kept = np.zeros(len(lab), bool)
        kept[r.crop.rod_index] = True
        rod = (lab == PART_ID["rod"]) & valid
        assert kept[rod].mean() >= 0.90, kept[rod].mean()
        not_rod = ~np.isin(lab, [PART_ID["rod"], PART_ID["rod_end"]])
        assert not_rod[kept].mean() < 0.01
        # The rod points the later stages use are averages of exactly those scan points.
        assert r.crop.rod_points_full == len(r.crop.rod_index)


def test_centerline_near_the_true_axis(runs):
    from scipy.spatial import cKDTree

    for s, r in runs:
        d, _ = cKDTree(s.truth.centerline_scan).query(r.centerline.points)
        assert np.median(d) < 0.3 and np.percentile(d, 90) < 1.0, (np.median(d), np.percentile(d, 90))


def test_rerun_from_normals_equals_a_fresh_run(runs, template):
    s, base = runs[1]
    for change in (
        {"normals": {"k": 20}},
        {"normals": {"k": 8}},
        {"features": {"p": 7000}},
        {"centerline": {"refine_iterations": 0}},
    ):
        cfg = PipelineConfig()
        for sec, kv in change.items():
            cfg = replace(cfg, **{sec: replace(getattr(cfg, sec), **kv)})
        again = run_pipeline(s.scan, template, cfg, previous=base)
        fresh = run_pipeline(s.scan, template, cfg)
        np.testing.assert_array_equal(again.feature_vector, fresh.feature_vector)
        assert {"preprocess", "registration", "crop"} <= set(again.reused)
        if "normals" in change:
            assert again.normals is not base.normals
            assert again.normals.neighbors is base.normals.neighbors  # the k-slider cache
        else:
            assert "normals" in again.reused


def test_features_follow_the_bolt_angle(runs):
    """Tightening moves the rod towards the bolt-top plane's level: median feature falls."""
    med = [float(np.median(r.feature_vector)) for _, r in runs]
    assert med[0] > med[1] > med[2], med


def test_feature_sets_on_synthetic_scans(runs, template):
    """Every named feature set is finite, of its documented length, and moves with the angle:
    gap-plus within 0.05 mm of the synthetic truth, the profile lower where the clip is pressed."""
    from cpd_viewer.featuresets import FEATURE_SETS, FeatureSetError, feature_vector

    vecs = {name: [feature_vector(name, r, template) for _, r in runs] for name in FEATURE_SETS}
    assert all(len(v) == len(r.feature_vector) for v, (_, r) in zip(vecs["cpd"], runs, strict=True))
    assert [len(v) for v in vecs["gap-plus"]] == [1, 1, 1]
    assert [len(v) for v in vecs["profile"]] == [64] * 3 and [len(v) for v in vecs["cpd-plus"]] == [131] * 3
    for name, vs in vecs.items():
        assert all(np.isfinite(v).all() for v in vs), name
    for (s, _), v in zip(runs, vecs["gap-plus"], strict=True):
        assert v[0] == pytest.approx(s.truth.arch_gap_mm, abs=0.05)
    prof = [float(np.mean(v)) for v in vecs["profile"]]
    assert prof[0] > prof[1] > prof[2], prof
    with pytest.raises(FeatureSetError, match="unknown feature set"):
        feature_vector("nope", runs[0][1], template)
