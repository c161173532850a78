"""The baselines' features on synthetic scans with known truth (the paper's Table 4 methods)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.stats import spearmanr

from cpd_viewer.evaluation import methods as M
from cpd_viewer.evaluation.methods import FeatureError, get_method


def _by_fastener(runs, f):
    rs = [r for r in runs if r.fastener == f]
    ref = next(r for r in rs if r.angle_deg == 0 and r.direction == "tighten")
    others = [r for r in rs if r is not ref]  # the loosening 0-degree scan is the 0-degree sample
    return ref, sorted(others, key=lambda r: r.angle_deg)


def test_all_pipelines_ran(tightening_runs):
    assert all(r.result.ok for r in tightening_runs), [
        (r.name, r.result.error) for r in tightening_runs if not r.result.ok
    ]


def test_midpoint_gap_tracks_the_true_arch_gap(tightening_runs, template):
    meas = np.array([M.midpoint_gap(r.result, template)["gap_mm"] for r in tightening_runs])
    truth = np.array([r.truth.arch_gap_mm for r in tightening_runs])
    assert np.corrcoef(meas, truth)[0, 1] > 0.95
    assert np.abs(meas - truth).max() < 0.3
    assert np.ptp(truth) > 2.0  # the gap closes over the states: the test is not trivial
    r = tightening_runs[0]
    np.testing.assert_allclose(M.gap_feature(r.result, None, template), [meas[0]])


def test_icp_rmse_grows_with_angle(tightening_runs, template):
    for f in (0, 1):
        ref, others = _by_fastener(tightening_runs, f)
        target = M.icp_reference(ref.result, template)
        feats = np.array([M.icp_feature(r.result, target, template) for r in others])
        angles = [r.angle_deg for r in others]
        rmse, fitness = feats[:, 0], feats[:, 1]
        a = np.asarray(angles)
        score = rmse / fitness  # the deformation no rigid ICP can remove
        assert spearmanr(angles, rmse).statistic > 0.6
        assert spearmanr(angles, score).statistic > 0.8
        assert score[a >= 180].mean() > 1.15 * score[a <= 45].mean()
        assert fitness[-1] < fitness[0]


def test_centerline_icp_rmse_grows_with_angle(tightening_runs, template):
    for f in (0, 1):
        ref, others = _by_fastener(tightening_runs, f)
        target = M.centerline_reference(ref.result, template)
        feats = np.array([M.centerline_icp_feature(r.result, target, template) for r in others])
        angles = [r.angle_deg for r in others]
        assert spearmanr(angles, feats[:, 0]).statistic > 0.8
        assert feats[-2, 0] > 1.4 * feats[0, 0]  # 225 degrees vs 0
        self_fit = M.centerline_icp_feature(ref.result, target, template)
        assert self_fit[0] == pytest.approx(0.0, abs=1e-9) and self_fit[1] == 1.0


def test_cpd_profile_resamples_to_the_pipeline_features(tightening_runs, template):
    cpd = get_method("cpd")
    for r in tightening_runs[:3]:
        prof = cpd.feature(r.result, None, template)
        assert len(prof) == r.result.features.n_centerline and np.all(np.diff(prof) >= 0)
        np.testing.assert_array_equal(cpd.inputs(prof, r.result.config), r.result.feature_vector)
        # as the cache stores it (float32), within float32 rounding
        np.testing.assert_allclose(
            cpd.inputs(prof.astype(np.float32), r.result.config), r.result.feature_vector, rtol=1e-6, atol=1e-5
        )


def test_gap_raises_a_feature_error_without_an_arch(tightening_runs, template):
    res = tightening_runs[0].result
    moved = replace(res.centerline, points=res.centerline.points + [200.0, 0.0, 0.0])
    with pytest.raises(FeatureError, match="symmetry plane"):
        M.midpoint_gap(replace(res, centerline=moved), template)


def test_method_stage_dependencies():
    icp, gap = get_method("icp"), get_method("gap")
    assert icp.fails_with("registration") and not icp.fails_with("centerline") and not icp.fails_with(None)
    assert gap.fails_with("crop") and not gap.fails_with("plane")
    assert get_method("cpd").fails_with("features") and icp.fails_with("load")
