"""The fastener's physics: travel, arch gap, toe contact, washer seat, hysteresis, variation."""

from __future__ import annotations

import numpy as np
import pytest

from cpd_viewer.synth import ANGLES_DEG, FastenerConfig, FastenerVariation, make_fastener
from cpd_viewer.synth import geometry as g
from cpd_viewer.synth.scanner import fastener_rng


@pytest.fixture(scope="module")
def fasteners():
    return [make_fastener(None)] + [make_fastener(fastener_rng(3, i), fastener_id=i) for i in range(4)]


def test_travel_is_pitch_times_angle(fasteners):
    f = fasteners[1]
    for a in (-2.25, 0.0, 45.0, 133.0, 270.0, 272.25):
        st = f.state(a, meshes=False)
        assert st.bolt_travel_mm == pytest.approx(3.0 * a / 360.0)
        assert st.bolt_top_z == pytest.approx(f.bolt_top_z0 - st.bolt_travel_mm)
        assert st.washer_bottom_z == pytest.approx(f.washer_bottom_z0 - st.bolt_travel_mm)


@pytest.mark.parametrize("direction", ["tighten", "loosen"])
def test_arch_gap_closes_monotonically_to_about_zero(fasteners, direction):
    for f in fasteners:
        gaps = [f.state(a, direction, meshes=False).arch_gap_mm for a in ANGLES_DEG]
        assert all(np.diff(gaps) < -0.3), gaps  # ~0.39 mm per 45 degrees
        assert 0.0 <= gaps[-1] <= 0.2
        lam = f.variation.arch_lambda
        # linear in the travel: gap = free gap - lambda * t
        t = np.array(ANGLES_DEG) * 3.0 / 360.0
        assert np.allclose(gaps, f.free_gap_mm - lam * t, atol=0.04)  # lowest point ~ at the apex (w = lambda)
        # past 270 (angle error) the arch rests on the block
        assert f.state(300.0, direction, meshes=False).arch_gap_mm == pytest.approx(0.0, abs=1e-6)


def test_toes_stay_on_the_rail_foot(fasteners):
    for f in fasteners:
        r = f.variation.rod_radius_mm
        for a in (0, 135, 270):
            c = f.state(a, meshes=False).centerline
            for toe in (c[:80], c[-80:]):
                assert f.foot_plane.distance(toe).min() == pytest.approx(r, abs=1e-3)
            # nowhere does the bar go into the foot
            over_foot = (c @ f.T_template_rail[:3, 1]) > g.RAIL_FOOT_EDGE_Y + f.variation.rail_dy_mm + 0.5
            assert f.foot_plane.distance(c[over_foot]).min() >= r - 1e-3


def test_inner_legs_move_with_the_washer_and_seat_it(fasteners):
    for f in fasteners:
        w0, w1 = f.sections.washer[0]
        free = f.free_centerline
        st = f.state(225, meshes=False)
        assert np.allclose(free[w0:w1, 2] - st.centerline[w0:w1, 2], st.bolt_travel_mm, atol=1e-9)
        # washer bottom = highest leg top under it (contact, no interpenetration)
        tops = f._leg_tops(free)
        assert tops.max() == pytest.approx(f.washer_bottom_z0)


def test_arms_bend_smoothly_between_toe_and_washer(fasteners):
    f = fasteners[0]
    d = f.free_centerline[:, 2] - f.state(270, meshes=False).centerline[:, 2]
    c, w0 = f.sections.contact[0], f.sections.washer[0][0]
    arm = d[c : w0 + 1]
    assert abs(arm[0]) < 0.05 and arm[-1] == pytest.approx(2.25, abs=1e-6)  # the toe slides up the slope a little
    assert (np.diff(arm) > -1e-9).all()  # monotone from the toe to the washer
    assert np.abs(np.diff(arm, 2)).max() < 1e-3  # no kinks (0.5 mm steps)


def test_hysteresis_loosening_lower_than_tightening(fasteners):
    for f in fasteners[1:]:
        h = f.variation.hysteresis_mm
        up = f.state(135, "tighten", meshes=False)
        down = f.state(135, "loosen", meshes=False)
        dz = up.centerline[:, 2] - down.centerline[:, 2]
        assert 0.03 <= dz.max() <= 0.1 and dz.max() == pytest.approx(h, rel=0.02)
        assert dz.min() > -1e-4
        assert up.bolt_travel_mm == down.bolt_travel_mm
        # no hysteresis at the ends of the range
        for a in (0, 270):
            up, down = f.state(a, "tighten", meshes=False), f.state(a, "loosen", meshes=False)
            assert np.allclose(up.centerline, down.centerline)


def test_variation_within_tolerances_and_deterministic():
    cfg = FastenerConfig()
    a = FastenerVariation.draw(np.random.default_rng(5), cfg)
    b = FastenerVariation.draw(np.random.default_rng(5), cfg)
    assert a.to_json() == b.to_json()
    for seed in range(20):
        v = FastenerVariation.draw(np.random.default_rng(seed), cfg)
        assert abs(v.rod_radius_mm - 6.5) <= 0.1
        assert abs(v.clip_dx_mm) <= 1 and abs(v.clip_dy_mm) <= 1 and abs(v.clip_yaw_deg) <= 1
        assert abs(v.bolt_head_height_mm - 14) <= 0.2
        assert 1.0 <= v.arch_lambda <= 1.1
        assert 0.03 <= v.hysteresis_mm <= 0.1
    f1 = make_fastener(fastener_rng(1, 2))
    f2 = make_fastener(fastener_rng(1, 2))
    assert np.array_equal(f1.free_centerline, f2.free_centerline)
    # the free shape differs between fasteners: placement (+-1 mm), free height, shape modes
    f3 = make_fastener(fastener_rng(1, 3))
    dev = np.linalg.norm(f1.free_centerline[::50] - f3.free_centerline[::50], axis=1)
    assert 0.05 < np.median(dev) < 3.0
    # ... and the shape perturbation alone scales with shape_variation_mm
    import dataclasses

    big = dataclasses.replace(FastenerConfig(), shape_variation_mm=0.3)
    spread = [np.std(FastenerVariation.draw(np.random.default_rng(i), big).shape_modes_mm) for i in range(50)]
    small = [
        np.std(FastenerVariation.draw(np.random.default_rng(i), FastenerConfig()).shape_modes_mm) for i in range(50)
    ]
    assert np.mean(spread) > 4 * np.mean(small)


def test_nominal_fastener_matches_design(fasteners):
    f = fasteners[0]
    c = f.free_centerline
    s = f.sections
    # toes near (+-62, 58) on the foot, apex near (0, 36), legs at x ~ +-14 under the washer
    for i in s.contact:
        assert abs(abs(c[i, 0]) - 62.5) < 1.5 and abs(c[i, 1] - 57) < 2.5
    assert c[s.apex, :2] == pytest.approx([0.0, 36.0], abs=0.3)
    assert np.abs(np.abs(c[s.washer[0][0] : s.washer[0][1], 0]) - 14).max() < 0.7
    assert f.washer_bottom_z0 == pytest.approx(37.5, abs=0.3)
    assert f.bolt_top_z0 == pytest.approx(f.washer_bottom_z0 + 4 + 14)
    lo, hi = FastenerConfig().arch_gap_at_max_range_mm
    assert f.free_gap_mm == pytest.approx(1.05 * 2.25 + 0.5 * (lo + hi))


def test_state_meshes_have_every_part(fasteners):
    st = fasteners[1].state(90)
    assert set(st.meshes) == {
        "slab",
        "plate_pad",
        "base_plate",
        "rail_pad",
        "rail",
        "insulation_block",
        "washer",
        "bolt",
        "rod",
        "rod_end",
    }
    with pytest.raises(ValueError, match="direction"):
        fasteners[1].state(90, "sideways")
