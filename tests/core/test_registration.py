"""Registration against the synthetic scanner's true pose: accuracy, the search range, failures."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from cpd_viewer.config import PipelineConfig, RegistrationConfig
from cpd_viewer.pipeline import registration_model, run_pipeline
from cpd_viewer.synth import NOMINAL_T_SCAN_TEMPLATE, ScannerConfig, make_fastener, scan_fastener
from cpd_viewer.template import load_template
from cpd_viewer.types import make_transform, rotation_about

SCALE = 0.5  # 640 x 512 px: 0.48 mm pixels at the plate


@pytest.fixture(scope="module")
def template():
    return load_template()


def pose_error(T_est: np.ndarray, T_true: np.ndarray) -> dict[str, float]:
    """Errors in the true template frame: yaw and tilt (degrees), x-y and z of the origin (mm)."""
    E = np.linalg.inv(T_true) @ T_est
    return {
        "yaw_deg": abs(float(np.degrees(np.arctan2(E[1, 0], E[0, 0])))),
        "tilt_deg": float(np.degrees(np.arccos(np.clip(E[2, 2], -1.0, 1.0)))),
        "xy_mm": float(np.hypot(E[0, 3], E[1, 3])),
        "z_mm": abs(float(E[2, 3])),
    }


def _scan(fastener_id: int, angle: int, seed: int, T: np.ndarray | None = None):
    fa = make_fastener(np.random.default_rng(fastener_id), fastener_id=fastener_id)
    return scan_fastener(
        fa, angle, "tighten", np.random.default_rng(seed), ScannerConfig(scale=SCALE), T_scan_template=T
    )


@pytest.mark.parametrize("fastener_id", [0, 3])
def test_accuracy_across_angles_and_fasteners(template, fastener_id):
    """The bolt sinks 2.25 mm from 0 to 270 degrees; the pose must not follow it."""
    for angle in (0, 90, 180, 270):
        s = _scan(fastener_id, angle, seed=100 * fastener_id + angle)
        res = run_pipeline(s.scan, template, stop_after="registration").registration
        assert res is not None and res.ok, res.diagnostics.messages if res else None
        e = pose_error(res.T_scan_template, s.truth.T_scan_template)
        assert e["yaw_deg"] < 0.3 and e["tilt_deg"] < 0.2, (angle, e)
        assert e["xy_mm"] < 0.5 and e["z_mm"] < 0.2, (angle, e)
        assert res.fitness > 0.9 and res.rmse < 0.6 and res.converged
        assert res.method == "features" and res.T_coarse is not None


@pytest.mark.parametrize(
    "dx,dy,dz,yaw,angle",
    [(20, 20, 5, 15, 0), (-20, -20, -5, -15, 270), (20, -20, 5, -15, 270), (-20, 20, -5, 15, 135), (0, 0, 0, 15, 90)],
)
def test_robust_to_20mm_and_15deg_off_nominal(template, dx, dy, dz, yaw, angle):
    """The coarse search range (+ the pose jitter in height and tilt)."""
    rng = np.random.default_rng(abs(dx) + abs(dy) + abs(yaw))
    tilt = rotation_about([1.0, 0.3, 0.0], np.radians(rng.uniform(-1, 1)))
    T = NOMINAL_T_SCAN_TEMPLATE @ make_transform(rotation_about([0, 0, 1], np.radians(yaw)) @ tilt, [dx, dy, dz])
    s = _scan(1, angle, seed=7, T=T)
    res = run_pipeline(s.scan, template, stop_after="registration").registration
    assert res.ok, res.diagnostics.messages
    e = pose_error(res.T_scan_template, s.truth.T_scan_template)
    assert e["yaw_deg"] < 0.3 and e["xy_mm"] < 0.5 and e["z_mm"] < 0.2, e
    coarse = pose_error(res.T_coarse, s.truth.T_scan_template)
    assert coarse["yaw_deg"] < 1.0 and coarse["xy_mm"] < 0.5, coarse  # the coarse stage did the search
    assert abs(res.coarse_yaw_deg - yaw) < 4.0  # (+ the synthetic tilt's share of yaw)


def test_failure_is_a_failed_stage_not_a_pose(template):
    s = _scan(2, 0, seed=3)
    # 1. The fastener moved beyond the search range: no bolt top near the nominal axis.
    T_far = make_transform(None, [60.0, 0.0, 0.0])
    far = run_pipeline(s.scan.points @ T_far[:3, :3].T + T_far[:3, 3], template)
    assert far.failed_stage in ("preprocess", "registration") and far.features is None
    # 2. A flat scene: nothing to register to.
    xy = np.random.default_rng(0).uniform(-120, 120, (50000, 2))
    flat = run_pipeline(np.c_[xy, np.full(len(xy), 600.0)], template)
    assert flat.failed_stage == "registration" and not flat.ok
    reg = flat.registration
    assert reg is not None and not reg.ok and reg.fitness == 0.0 and reg.diagnostics.messages
    with pytest.raises(ValueError, match="registration failed"):
        _ = flat.feature_vector
    # 3. The bolt hidden (its head's points removed): a clear message, not a guess.
    lab = s.truth.point_labels(s.scan)
    from cpd_viewer.synth import PART_ID

    keep = ~np.isin(lab, [PART_ID["bolt"]])
    no_bolt = run_pipeline(s.scan.points[keep], template)
    assert no_bolt.failed_stage == "registration"
    assert "bolt axis" in no_bolt.error


def test_icp_method_and_bare_template_points_still_work(template):
    s = _scan(0, 45, seed=11)
    cfg = PipelineConfig(registration=RegistrationConfig(method="icp"))
    res = run_pipeline(s.scan, template, cfg, stop_after="registration").registration
    assert res.ok and res.method == "icp"
    e = pose_error(res.T_scan_template, s.truth.T_scan_template)
    assert e["yaw_deg"] < 3.0 and e["xy_mm"] < 2.0 and e["z_mm"] < 1.5, e  # ICP slides on the flat parts
    from cpd_viewer.core.registration import register

    bare = register(
        s.scan.points,
        template.registration_points,
        template.nominal_T_scan_template,
        RegistrationConfig(),
        bolt_top_box=(template.bolt_top_box.min, template.bolt_top_box.max),
    )
    assert bare.method == "icp" and bare.ok


def test_model_is_prepared_once_per_template(template):
    cfg = RegistrationConfig()
    m = registration_model(template, cfg)
    assert registration_model(template, cfg) is m
    assert m.has_features and abs(m.axis_top_radius_mm - 18.0) < 0.5 and len(m.outline) >= 3
    assert registration_model(template, replace(cfg, template_points=500)).fit_points.shape[0] <= 1000


def test_unorganized_shuffled_scan_registers(template):
    """No pixel grid (a PLY in any point order): the same accuracy from a plain stride."""
    s = _scan(2, 180, seed=21)
    pts = s.scan.points[np.random.default_rng(0).permutation(s.scan.n_points)]
    res = run_pipeline(pts, template, stop_after="registration").registration
    assert res.ok, res.diagnostics.messages
    e = pose_error(res.T_scan_template, s.truth.T_scan_template)
    assert e["yaw_deg"] < 0.3 and e["xy_mm"] < 0.5 and e["z_mm"] < 0.2, e
