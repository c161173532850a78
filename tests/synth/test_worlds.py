"""Fastener families and world presets of the synthetic scanner."""

from __future__ import annotations

import math
from dataclasses import asdict

import numpy as np
import pytest

from cpd_viewer.synth import FastenerConfig, ScannerConfig, make_fastener, scan_fastener
from cpd_viewer.synth import geometry as g
from cpd_viewer.synth.worlds import PRESETS, describe, world


def test_default_preset_is_exactly_the_scanner_defaults():
    w = world("default")
    assert asdict(w.fastener) == asdict(FastenerConfig()) and asdict(w.scanner) == asdict(ScannerConfig())
    assert describe(w) == {"name": "default", "fastener": {}, "scanner": {}}


def test_wide_spans_the_tolerances_the_issue_names():
    w = world("wide")
    f, s = w.fastener, w.scanner
    assert f.shape_variation_mm >= 0.2 and f.arch_lambda_range == (1.0, 1.3)
    assert f.arch_gap_at_max_range_mm == (0.0, 0.5) and f.preload_range_mm == (0.0, 0.2)
    assert s.pose_jitter_tilt_deg == 5.0


@pytest.mark.parametrize("name", PRESETS)
def test_every_preset_assembles_and_scans(name):
    w = world(name, scale=0.25)
    f = make_fastener(np.random.default_rng(1), w.fastener, fastener_id=1)
    s0 = scan_fastener(f, 0, "tighten", np.random.default_rng(2), w.scanner)
    s1 = scan_fastener(f, 270, "tighten", np.random.default_rng(3), w.scanner)
    assert s0.scan.n_points > 50_000
    # the bolt sinks by the travel; the arch closes to its residual gap
    assert s0.truth.bolt_top_z_template - s1.truth.bolt_top_z_template == pytest.approx(
        s1.truth.bolt_travel_mm - s0.truth.bolt_travel_mm, abs=1e-9
    )
    assert 0.0 <= s1.truth.arch_gap_mm <= w.fastener.arch_gap_at_max_range_mm[1] + 0.02
    assert s0.truth.arch_gap_mm > s1.truth.arch_gap_mm + 1.5


def test_unknown_world_parts_are_named():
    with pytest.raises(ValueError, match="unknown family 'vossloh'"):
        world("vossloh/wide")
    with pytest.raises(ValueError, match="unknown tolerances"):
        world("wj8/loose")
    with pytest.raises(ValueError, match="unknown camera"):
        world("wj8/default/z")


def test_hex_head_mesh_has_a_chamfered_top():
    m = g.hex_head_mesh(18.0, 40.0, 55.0, 30.0)
    assert m.is_watertight and m.is_convex
    top = m.vertices[np.isclose(m.vertices[:, 2], 55.0)]
    r = np.hypot(top[:, 0], top[:, 1])
    assert r.max() == pytest.approx(0.95 * 18.0, abs=1e-6)  # the flat top: a disk inside the flats
    corner = 18.0 / math.cos(math.pi / 6)
    assert np.hypot(m.vertices[:, 0], m.vertices[:, 1]).max() == pytest.approx(corner, abs=1e-6)
    z_corner = m.vertices[np.isclose(np.hypot(m.vertices[:, 0], m.vertices[:, 1]), corner), 2].max()
    assert z_corner == pytest.approx(55.0 - (corner - 0.95 * 18.0) * math.tan(math.radians(30)), abs=1e-6)


def test_flange_is_part_of_the_bolt_and_centred():
    cfg = world("hex-flange").fastener
    f = make_fastener(np.random.default_rng(4), cfg)
    st = f.state(90.0)
    assert "washer" not in st.meshes and len(st.meshes["bolt"]) == 2
    assert np.allclose(f.washer_center, 0.0)
    assert st.bolt_top_z - st.washer_bottom_z == pytest.approx(
        cfg.washer_thickness_mm + f.variation.bolt_head_height_mm
    )


def test_preload_deflects_the_clip_at_zero_and_the_arch_still_closes():
    base = FastenerConfig()
    pre = FastenerConfig(preload_range_mm=(0.2, 0.2))
    f0, f1 = make_fastener(None, base), make_fastener(None, pre)
    assert f1.variation.preload_mm == 0.2
    # at 0 degrees the preloaded clip is already pressed 0.2 mm: the bolt sits lower
    assert f1.state(0.0).bolt_top_z == pytest.approx(f0.state(0.0).bolt_top_z - 0.2, abs=1e-5)
    assert f1.state(270.0).arch_gap_mm == pytest.approx(f0.state(270.0).arch_gap_mm, abs=0.01)


def test_older_seeds_draw_the_same_fasteners():
    """Preload is drawn last: a config without it draws every other value as before."""
    v = make_fastener(np.random.default_rng(5), FastenerConfig()).variation
    v2 = make_fastener(np.random.default_rng(5), FastenerConfig(preload_range_mm=(0.0, 0.2))).variation
    assert v.arch_lambda == v2.arch_lambda and v.hysteresis_mm == v2.hysteresis_mm and v2.preload_mm > 0


def test_clip_layouts_differ_where_it_matters():
    a, _, _, ia = g.clip_control_points(30.0, "w1")
    b, _, _, ib = g.clip_control_points(30.0, "w2")
    assert ia == ib
    assert abs(a[ia["leg_R"], 0]) < abs(b[ib["leg_R"], 0])  # legs wider apart
    assert a[ia["toe_R"], 0] > b[ib["toe_R"], 0]  # toes nearer the bolt


def test_camera_b_sees_the_same_field_from_closer():
    w = world("wj8/default/b", scale=0.25)
    f = make_fastener(None, w.fastener)
    s = scan_fastener(f, 135, "tighten", np.random.default_rng(0), w.scanner)
    assert s.truth.T_scan_template[2, 3] == pytest.approx(480.0, abs=6.0)
    assert np.nanmedian(s.grid[..., 2]) < 520.0


def test_synth_template_regions_fit_the_family():
    from cpd_viewer.core.regions import Cylinder, HalfSpace
    from cpd_viewer.synth.template_spec import flat_top_radius, synth_regions

    cfg = world("hex-flange").fastener
    r = synth_regions(cfg)
    names = [x.name for x in r["crop"]]
    assert names == ["bolt", "base_plate", "insulation_block", "rail_foot"]
    bolt = r["crop"][0]
    assert isinstance(bolt, Cylinder) and bolt.radius > 18.0 / math.cos(math.pi / 6)
    assert isinstance(r["crop"][3], HalfSpace)
    assert isinstance(r["bolt_top"], Cylinder) and r["bolt_top"].radius < flat_top_radius(cfg)
    # every fastener's top, at every angle, is inside the bolt-top region's heights
    f = make_fastener(np.random.default_rng(9), cfg)
    for a in (0.0, 270.0):
        z = f.state(a, meshes=False).bolt_top_z
        assert r["bolt_top"].z0 < z < r["bolt_top"].z1
