"""Registration under scanner tilt, on round and hex heads (issue: registration that holds under tilt).

Each coarse step works in the frame of what was measured before it (plate plane, then the head
top in that frame, then iterate). Known answer: the synthetic scanner's true pose, at the corners
of the range the field sees: +-5 degrees of tilt about each axis, +-20 mm, +-15 degrees of yaw;
bolt axis within 0.1 mm, yaw within 0.1 degree on every scan.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cpd_viewer.pipeline import run_pipeline
from cpd_viewer.synth.scanner import make_fastener, nominal_T_scan_template, scan_fastener
from cpd_viewer.synth.worlds import world
from cpd_viewer.types import make_transform, rotation_about
from tests.conftest import family_template

SCALE = 0.5

POSES = [  # (dx, dy, dz mm, yaw, pitch, roll degrees): the corners of the range, and tilt alone
    (20, 20, 5, 15, 5, 5),
    (-20, -20, -5, -15, -5, -5),
    (20, -20, 5, -15, 5, -5),
    (-20, 20, -5, 15, -5, 5),
    (0, 0, 0, 0, 5, 0),
    (0, 0, 0, 0, 0, -5),
]


def _T(dx: float, dy: float, dz: float, yaw: float, pitch: float, roll: float, standoff: float) -> np.ndarray:
    R = (
        rotation_about([0, 0, 1], math.radians(yaw))
        @ rotation_about([0, 1, 0], math.radians(pitch))
        @ rotation_about([1, 0, 0], math.radians(roll))
    )
    return nominal_T_scan_template(standoff) @ make_transform(R, [dx, dy, dz])


def axis_and_yaw_error(T_est: np.ndarray, T_true: np.ndarray, top_z: float) -> tuple[float, float, float]:
    """(bolt axis offset at the plate, at the bolt top (mm), yaw error (degrees)), true frame."""
    E = np.linalg.inv(T_true) @ T_est
    top = E @ np.array([0.0, 0.0, top_z, 1.0])
    return (
        float(np.hypot(E[0, 3], E[1, 3])),
        float(np.hypot(top[0], top[1])),
        abs(float(np.degrees(np.arctan2(E[1, 0], E[0, 0])))),
    )


@pytest.mark.parametrize("world_name", ["default", "hex-flange/default", "hex-washer/wide"])
def test_axis_and_yaw_at_5_degrees_tilt_20_mm_15_degrees_yaw(world_name):
    w = world(world_name, scale=SCALE)
    tpl = family_template(world_name)
    fastener = make_fastener(np.random.default_rng(3), w.fastener, fastener_id=3)
    worst = (0.0, 0.0)
    for i, pose in enumerate(POSES):
        angle = (0, 135, 270)[i % 3]
        T = _T(*pose, standoff=w.scanner.standoff_mm)
        s = scan_fastener(fastener, angle, "tighten", np.random.default_rng(50 + i), w.scanner, T_scan_template=T)
        res = run_pipeline(s.scan, tpl, stop_after="registration").registration
        assert res is not None and res.ok, (pose, res.diagnostics.messages if res else None)
        ax_plate, ax_top, yaw = axis_and_yaw_error(
            res.T_scan_template, s.truth.T_scan_template, s.truth.bolt_top_z_template
        )
        assert ax_plate < 0.1 and ax_top < 0.1, (world_name, pose, ax_plate, ax_top)
        assert yaw < 0.1, (world_name, pose, yaw)
        assert res.tilt_deg == pytest.approx(
            math.degrees(math.acos(np.clip((np.linalg.inv(tpl.nominal_T_scan_template) @ T)[2, 2], -1, 1))), abs=0.05
        )
        worst = (max(worst[0], ax_top), max(worst[1], yaw))
    assert worst[0] > 0.0  # the errors were measured, not skipped


def test_a_level_rail_foot_is_not_taken_for_the_plate():
    """Tilted 5 degrees towards the rail, the foot's 1:4 top is nearly as level as the plate and
    as large in the scan; the head's top, level only in the true plate frame, decides."""
    w = world("hex-washer/wide", scale=SCALE)
    tpl = family_template("hex-washer/wide")
    fastener = make_fastener(np.random.default_rng(8), w.fastener, fastener_id=8)
    T = _T(0, 0, 0, 0, 0, -5, w.scanner.standoff_mm)  # roll -5: the rail side comes up towards level
    s = scan_fastener(fastener, 270, "tighten", np.random.default_rng(2), w.scanner, T_scan_template=T)
    res = run_pipeline(s.scan, tpl, stop_after="registration").registration
    assert res.ok, res.diagnostics.messages
    assert axis_and_yaw_error(res.T_scan_template, s.truth.T_scan_template, s.truth.bolt_top_z_template)[1] < 0.1


def test_rim_centre_is_unbiased_where_one_side_of_the_rim_loses_pixels():
    """The head top's centre from its rim, not its centroid: drop a third of the rim pixels on
    one side only (what flying pixels next to the lit washer do) and the centre stays."""
    from cpd_viewer.core.registration_features import _rim_centre

    rng = np.random.default_rng(0)
    R = 18.0
    g = np.arange(-R, R + 1e-9, 0.25)
    xx, yy = np.meshgrid(g, g)
    pts = np.c_[xx.ravel(), yy.ravel()]
    pts = pts[np.hypot(pts[:, 0], pts[:, 1]) <= R]
    r = np.hypot(pts[:, 0], pts[:, 1])
    lose = (r > R - 0.5) & (pts[:, 0] > 0) & (rng.random(len(pts)) < 0.35)
    kept = pts[~lose]
    centroid = kept.mean(axis=0)
    assert centroid[0] < -0.02  # the bias the centroid has
    sel = np.c_[kept, np.zeros(len(kept))] + [1.0, -2.0, 0.0]
    c = _rim_centre(sel, centroid + [1.0, -2.0], R)
    err = float(np.hypot(c[0] - 1.0, c[1] + 2.0))
    assert err < 0.02 and err < 0.2 * abs(centroid[0])  # a fifth of the centroid's bias at most
