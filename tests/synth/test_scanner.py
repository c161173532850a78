"""The synthetic camera: determinism, protocol, occlusion, shadows, noise, pose, rod geometry."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial import cKDTree

from cpd_viewer.synth import (
    NOMINAL_T_SCAN_TEMPLATE,
    PART_ID,
    ScannerConfig,
    make_fastener,
    pose_jitter,
    protocol,
    scan_fastener,
    scan_step,
)
from cpd_viewer.synth.camera import _closest_on_segments
from cpd_viewer.types import invert_transform, transform_points

from .conftest import MEDIUM, SMALL


def _dist_to_polyline(p: np.ndarray, line: np.ndarray) -> np.ndarray:
    _, i = cKDTree(line).query(p)
    _, d = _closest_on_segments(p, np.clip(i, 0, len(line) - 2), line)
    return d


def test_same_seed_same_scan_different_seed_different(fastener):
    a = scan_fastener(fastener, 90, "loosen", np.random.default_rng(1), SMALL)
    b = scan_fastener(fastener, 90, "loosen", np.random.default_rng(1), SMALL)
    c = scan_fastener(fastener, 90, "loosen", np.random.default_rng(2), SMALL)
    assert np.array_equal(a.grid, b.grid, equal_nan=True)
    assert np.array_equal(a.truth.labels, b.truth.labels)
    assert np.array_equal(a.truth.T_scan_template, b.truth.T_scan_template)
    assert not np.array_equal(a.grid, c.grid, equal_nan=True)


def test_scan_is_organized_mm_camera_frame(medium_scan):
    s = medium_scan.scan
    assert s.is_organized and s.organized_shape == (512, 640)
    assert np.array_equal(s.to_organized(), medium_scan.grid, equal_nan=True)
    z = s.points[:, 2]
    assert 400 < np.median(z) < 650  # mm from the camera, looking down (+z)
    # field of view ~307 x 246 mm at 600 mm (ray angles of all points)
    ext = np.ptp(s.points[:, :2] / z[:, None], axis=0) * 600
    assert ext[0] == pytest.approx(1280 / 2500 * 600, rel=0.01)
    assert ext[1] == pytest.approx(1024 / 2500 * 600, rel=0.01)


def test_protocol_order_and_counts():
    steps = list(protocol(3, 5))
    assert len(steps) == 3 * 70
    f0 = [s for s in steps if s.fastener_id == 0]
    assert [s.index for s in f0] == list(range(70))
    assert [s.angle_deg for s in f0[::5]] == [0, 45, 90, 135, 180, 225, 270, 270, 225, 180, 135, 90, 45, 0]
    assert [s.direction for s in f0[::5]] == ["tighten"] * 7 + ["loosen"] * 7
    assert [s.repeat for s in f0[:10]] == [0, 1, 2, 3, 4] * 2
    assert all(s.state == s.angle_deg // 45 + 1 for s in steps)
    assert [s.fastener_id for s in steps] == sorted(s.fastener_id for s in steps)
    assert len({s.name for s in steps}) == len(steps)


def test_protocol_truth_travel_and_angle_error(fastener):
    seed = 4
    steps = [s for s in protocol(1, 2) if s.angle_deg in (0, 135, 270)]
    by_state: dict[tuple[str, int], float] = {}
    cheap = replace(SMALL, scale=0.1)
    for st in steps:
        s = scan_step(fastener, st, seed, cheap)
        t = s.truth
        assert abs(t.true_angle_deg - st.angle_deg) <= 2.25
        assert t.bolt_travel_mm == pytest.approx(3.0 * t.true_angle_deg / 360.0)
        assert (t.state, t.angle_deg, t.direction) == (st.state, st.angle_deg, st.direction)
        # the repeats of a state share its setting error; the scans differ
        prev = by_state.setdefault((st.direction, st.angle_deg), t.true_angle_deg)
        assert prev == t.true_angle_deg


def test_pose_jitter_within_bounds(rng):
    cfg = ScannerConfig()
    for _ in range(200):
        T, p = pose_jitter(rng, cfg)
        assert max(abs(p["dx_mm"]), abs(p["dy_mm"]), abs(p["dz_mm"])) <= 5
        assert abs(p["yaw_deg"]) <= 3 and abs(p["pitch_deg"]) <= 1 and abs(p["roll_deg"]) <= 1
        ang = math.degrees(math.acos((np.trace(T[:3, :3]) - 1) / 2))
        assert ang <= math.sqrt(3**2 + 2 * 1**2) + 1e-9


def test_truth_pose_is_nominal_times_jitter(medium_scan):
    t = medium_scan.truth
    J = invert_transform(NOMINAL_T_SCAN_TEMPLATE) @ t.T_scan_template
    assert np.allclose(J[:3, 3], [t.pose_jitter[k] for k in ("dx_mm", "dy_mm", "dz_mm")])
    assert math.degrees(math.atan2(J[1, 0], J[0, 0])) == pytest.approx(t.pose_jitter["yaw_deg"], abs=1e-6)
    # centerline given in both frames
    assert np.allclose(transform_points(t.T_scan_template, t.centerline_template), t.centerline_scan)


def test_rod_points_lie_on_the_true_tube(medium_scan):
    s, t = medium_scan.scan, medium_scan.truth
    lab = t.point_labels(s)
    rod = (lab == PART_ID["rod"]) & ~t.point_outliers(s)
    assert rod.sum() > 20_000
    d = _dist_to_polyline(s.points[rod], t.centerline_scan) - t.rod_radius_mm
    sigma = t.noise_sigma_mm
    assert abs(np.mean(d)) < 0.1 * sigma
    assert np.std(d) < 1.05 * sigma  # noise along the ray, projected on the surface normal
    assert np.abs(d).max() < 6 * sigma
    # the noise-free points are exactly on the tube (the mesh facets are refined away)
    tp = t.true_points.reshape(-1, 3)[s.pixel_index[rod]].astype(float)
    d0 = _dist_to_polyline(tp, t.centerline_scan) - t.rod_radius_mm
    assert np.abs(d0).max() < 0.001


def test_occlusion_no_undersides_nothing_under_the_washer(medium_scan):
    s, t = medium_scan.scan, medium_scan.truth
    lab = t.point_labels(s)
    rod = lab == PART_ID["rod"]
    n = t.normals.reshape(-1, 3)[s.pixel_index[rod]]
    p = t.true_points.reshape(-1, 3)[s.pixel_index[rod]]
    to_cam = -p / np.linalg.norm(p, axis=1, keepdims=True)
    assert ((n * to_cam).sum(1) > 0).all()  # every rod hit faces the camera
    n_template = n @ t.T_scan_template[:3, :3]  # rotate back: template +z is up
    assert n_template[:, 2].min() > -0.5  # no undersides
    p_t = transform_points(invert_transform(t.T_scan_template), s.points[rod])
    assert np.linalg.norm(p_t[:, :2], axis=1).min() > 25.0  # the washer (radius 26) hides the legs


def test_projector_shadows(fastener):
    T = NOMINAL_T_SCAN_TEMPLATE
    a = scan_fastener(fastener, 0, "tighten", np.random.default_rng(3), SMALL, T_scan_template=T)
    b = scan_fastener(
        fastener, 0, "tighten", np.random.default_rng(3), replace(SMALL, projector_baseline_mm=0.0), T_scan_template=T
    )
    assert a.truth.render_stats["shadowed"] > 2000 > 50 > b.truth.render_stats["shadowed"]
    # shadows fall on the side away from the projector (at +x): the rod casting one is to its right
    lost = (b.truth.labels > 0) & (a.truth.labels == 0) & (b.truth.labels == PART_ID["base_plate"])
    rod_b = b.truth.labels == PART_ID["rod"]
    right = left = 0
    for r, c in zip(*np.nonzero(lost), strict=True):
        right += rod_b[r, c + 1 : c + 10].any()
        left += rod_b[r, max(c - 9, 0) : c].any()
    assert right > 5 * max(left, 1)


def test_noise_level_on_the_flat_bolt_top(fastener):
    for sigma_range in ((0.02, 0.02), (0.04, 0.04)):
        cfg = replace(MEDIUM, noise_sigma_range_mm=sigma_range, flying_pixel_prob=0.0, outliers_per_megapixel=0.0)
        s = scan_fastener(fastener, 180, "tighten", np.random.default_rng(9), cfg)
        t = s.truth
        p_t = transform_points(invert_transform(t.T_scan_template), s.scan.points)
        top = (
            (t.point_labels(s.scan) == PART_ID["bolt"])
            & (np.linalg.norm(p_t[:, :2], axis=1) < 16)
            & (np.abs(p_t[:, 2] - t.bolt_top_z_template) < 1)
        )
        q = s.scan.points[top]
        assert len(q) > 1500
        c = q.mean(0)
        _, sv, vt = np.linalg.svd(q - c, full_matrices=False)
        resid = (q - c) @ vt[2]
        assert resid.std() == pytest.approx(sigma_range[0], rel=0.1)
        # the fitted plane is the true bolt-top plane
        assert abs(abs(vt[2] @ t.bolt_top_normal) - 1) < 1e-4
        assert abs(t.bolt_top_normal @ c + t.bolt_top_offset) < 0.01


def test_dropout_grows_with_incidence(medium_scan):
    t = medium_scan.truth
    n = t.normals.reshape(-1, 3)
    p = t.true_points.reshape(-1, 3)
    ok = np.isfinite(p[:, 0]) & (t.labels.reshape(-1) == PART_ID["rod"])
    to_cam = -p[ok] / np.linalg.norm(p[ok], axis=1, keepdims=True)
    inc = np.degrees(np.arccos(np.clip((n[ok] * to_cam).sum(1), -1, 1)))
    # On a bar seen from above, points spread evenly across the image: their incidence has density
    # ~cos(angle), so without dropout [82, 88] would hold 0.30 x the points of [70, 76].
    h = np.histogram(inc, bins=[70, 76, 82, 88])[0]
    assert h[2] < 0.2 * h[0]
    assert inc.max() < 88.0


def test_outliers_and_flying_pixels_are_flagged(medium_scan):
    st = medium_scan.truth.render_stats
    assert st["flying"] > 0 and st["valid"] == medium_scan.scan.n_points
    frac = medium_scan.truth.outliers.sum() / st["pixels"]
    assert 1e-4 < frac < 0.01


def test_ideal_scanner_is_noise_free(fastener):
    s = scan_fastener(fastener, 45, "tighten", np.random.default_rng(0), ScannerConfig.ideal(0.25))
    t = s.truth
    assert t.pose_jitter == {k: 0.0 for k in t.pose_jitter} and t.outliers.sum() == 0
    tp = t.true_points.reshape(-1, 3)[s.scan.pixel_index]
    assert np.abs(tp - s.scan.points).max() < 1e-3  # float32 truth


def test_rod_radius_and_nominal_fastener_truth():
    f = make_fastener(None)
    s = scan_fastener(f, 270, "tighten", np.random.default_rng(0), replace(SMALL, scale=0.1), true_angle_deg=270.0)
    assert s.truth.rod_radius_mm == 6.5
    assert 0.0 <= s.truth.arch_gap_mm <= 0.2
    assert s.truth.bolt_travel_mm == 2.25
    with pytest.raises(ValueError, match="seven states"):
        scan_fastener(f, 100, "tighten", np.random.default_rng(0), SMALL)
