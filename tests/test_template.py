"""The shipped WJ-8 template: it loads, its parts are what the camera sees, and its boxes leave the
rod (and only the rod) on synthetic scans at every angle (the ``template`` command that builds
one: tests/commands/test_template.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from cpd_viewer.synth import ANGLES_DEG, PART_ID, ScannerConfig, make_fastener, scan_fastener
from cpd_viewer.synth.camera import _closest_on_segments
from cpd_viewer.synth.scanner import fastener_rng
from cpd_viewer.template import DEFAULT_TEMPLATE_DIR, load_template
from cpd_viewer.types import invert_transform, transform_points

REPO = Path(__file__).resolve().parent.parent
BOXES = REPO / "scripts" / "wj8_boxes.json"
ROD = (PART_ID["rod"], PART_ID["rod_end"])


@pytest.fixture(scope="module")
def template():
    return load_template()


def test_shipped_template_loads(template):
    assert template.path == DEFAULT_TEMPLATE_DIR
    assert template.name == "WJ-8" and template.rod_radius_mm == 6.5 and template.thread_pitch_mm == 3.0
    assert np.allclose(template.nominal_T_scan_template, [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 600], [0, 0, 0, 1]])
    assert set(template.parts) == {"bolt", "base_plate", "insulation_block", "rod_centerline"}
    for name in template.registration_parts:
        assert 2000 <= len(template.parts[name]) <= 12000, name
    # The nominal clip centerline: a ~1 mm polyline from toe to toe, not a registration part.
    cl = template.parts["rod_centerline"]
    assert "rod_centerline" not in template.registration_parts
    steps = np.linalg.norm(np.diff(cl, axis=0), axis=1)
    assert 0.8 < np.median(steps) < 1.2 and steps.max() < 2.0
    assert abs(abs(cl[0, 0]) - 62.5) < 2 and abs(abs(cl[-1, 0]) - 62.5) < 2
    bolt = template.parts["bolt"]
    # bolt head top (z ~55.3) and washer top (~41.3), inside the washer's radius
    assert np.linalg.norm(bolt[:, :2], axis=1).max() < 26.1
    assert bolt[:, 2].max() == pytest.approx(55.33, abs=0.05)
    assert np.allclose(template.parts["base_plate"][:, 2], 0.0, atol=1e-3)  # float32 ray hits
    blk = template.parts["insulation_block"]
    assert np.allclose(blk[:, 2], 20.0, atol=1e-3) and blk[:, 1].min() >= 18.0 - 1e-3
    # ~0.5 mm spacing on the bolt
    d, _ = cKDTree(bolt).query(bolt, k=2)
    assert 0.35 < np.median(d[:, 1]) < 0.65
    names = {b.name for b in template.crop_boxes}
    assert names == {"bolt", "base_plate", "insulation_block", "rail_foot"}


def test_boxes_file_matches_the_shipped_template(template):
    spec = json.loads(BOXES.read_text())
    assert [b["name"] for b in spec["crop_boxes"]] == [b.name for b in template.crop_boxes]
    for b, tb in zip(spec["crop_boxes"], template.crop_boxes, strict=True):
        assert np.allclose(b["min"], tb.min) and np.allclose(b["max"], tb.max)
    assert np.allclose(spec["bolt_top_box"]["min"], template.bolt_top_box.min)


def _crop(template, p_t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(in_roi, kept): kept = inside the ROI and outside every crop box (template frame)."""
    in_roi = template.roi.contains(p_t)
    removed = np.zeros(len(p_t), bool)
    for b in template.crop_boxes:
        removed |= b.contains(p_t)
    return in_roi, in_roi & ~removed


@pytest.fixture(scope="module")
def synthetic_scans():
    """3 fasteners x 7 angles (one at its extreme setting error), 400 x 320 px."""
    cfg = ScannerConfig(scale=0.3125)
    scans = []
    for fid in range(3):
        fa = make_fastener(fastener_rng(2024, fid), fastener_id=fid)
        for k, a in enumerate(ANGLES_DEG):
            direction = "tighten" if (fid + k) % 2 else "loosen"
            true = a + {0: -2.25, 270: 2.25}.get(a, 0.0)
            rng = np.random.default_rng(100 * fid + k)
            scans.append(scan_fastener(fa, a, direction, rng, cfg, true_angle_deg=true))
    return scans


def test_crop_boxes_keep_the_rod_and_only_the_rod(template, synthetic_scans):
    for s in synthetic_scans:
        t = s.truth
        p_t = transform_points(invert_transform(t.T_scan_template), s.scan.points)  # the TRUE pose
        lab_all = t.point_labels(s.scan)
        assert not (np.isin(lab_all, ROD) & ~template.roi.contains(p_t)).any()  # the clip lies inside the ROI
        near = template.roi.grown(5.0).contains(p_t)
        p_t = p_t[near]
        lab = t.point_labels(s.scan)[near]
        good = ~t.point_outliers(s.scan)[near]  # flying pixels / outliers are the preprocess stage's job
        in_roi, kept = _crop(template, p_t)
        rod = np.isin(lab, ROD) & good
        # rod points within 0.3 mm of the true tube (i.e. the visible surface) survive >= 90 %
        cl = t.centerline_template
        _, i = cKDTree(cl).query(p_t[rod])
        _, d = _closest_on_segments(p_t[rod], np.clip(i, 0, len(cl) - 2), cl)
        on_tube = np.zeros(len(p_t), bool)
        on_tube[np.flatnonzero(rod)[np.abs(d - t.rod_radius_mm) < 0.3]] = True
        survive = (on_tube & kept).sum() / on_tube.sum()
        assert survive >= 0.9, (t.fastener_id, t.angle_deg, survive)
        # < 1 % of what survives is not rod
        kept_good = kept & good
        foreign = (kept_good & ~np.isin(lab, ROD)).sum() / kept_good.sum()
        assert foreign < 0.01, (t.fastener_id, t.angle_deg, foreign)


def test_bolt_top_box_holds_only_the_flat_top(template, synthetic_scans):
    for s in synthetic_scans:
        t = s.truth
        p_t = transform_points(invert_transform(t.T_scan_template), s.scan.points)
        good = ~t.point_outliers(s.scan)
        inside = template.bolt_top_box.contains(p_t) & good
        assert inside.sum() > 500
        assert (t.point_labels(s.scan)[inside] == PART_ID["bolt"]).all()
        assert np.abs(p_t[inside, 2] - t.bolt_top_z_template).max() < 0.3
        # its z range has 1.5 mm to spare at every angle
        assert template.bolt_top_box.min[2] + 1.5 <= t.bolt_top_z_template <= template.bolt_top_box.max[2] - 1.5


def test_block_top_box_holds_only_the_block_top(template, synthetic_scans):
    bt = template.midpoint_gap["block_top_box"]
    lo, hi = np.array(bt["min"]), np.array(bt["max"])
    assert template.midpoint_gap["slab_half_width_mm"] == 3.0
    for s in synthetic_scans[::3]:
        t = s.truth
        p_t = transform_points(invert_transform(t.T_scan_template), s.scan.points)
        inside = np.all((p_t >= lo) & (p_t <= hi), axis=1) & ~t.point_outliers(s.scan)
        assert inside.sum() > 300
        assert (t.point_labels(s.scan)[inside] == PART_ID["insulation_block"]).all()


def test_registration_parts_match_what_the_camera_sees(template, synthetic_scans):
    """The template's parts lie on the scanned surfaces (true pose, noise only)."""
    s = synthetic_scans[0]
    t = s.truth
    p_t = transform_points(invert_transform(t.T_scan_template), s.scan.points)
    lab = t.point_labels(s.scan)
    for part, labels in {
        "bolt": ("bolt", "washer"),
        "base_plate": ("base_plate",),
        "insulation_block": ("insulation_block",),
    }.items():
        q = p_t[np.isin(lab, [PART_ID[n] for n in labels]) & ~t.point_outliers(s.scan)]
        d, _ = cKDTree(q).query(template.parts[part])
        assert np.median(d) < 2.0, part  # at 0.94 mm pixels; the fastener differs from nominal by ~1 mm


def test_template_registers_without_bias_on_the_nominal_scan(template):
    """The true pose is a fixed point of point-to-point ICP (Open3D, independent of the pipeline)
    of the template parts onto a noise-free scan of the nominal fastener: the template holds what
    such a scan holds (projector shadows included; a template without them slid ~1.4 mm)."""
    import open3d as o3d

    s = scan_fastener(
        make_fastener(None), 0, "tighten", np.random.default_rng(0), ScannerConfig.ideal(0.5), true_angle_deg=0.0
    )
    T_true = s.truth.T_scan_template
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(template.registration_points))
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(s.scan.points))
    res = o3d.pipelines.registration.registration_icp(
        src,
        dst,
        2.0,
        T_true,
        o3d.pipelines.registration.TransformationEstimationPointToPoint(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=200, relative_fitness=1e-9, relative_rmse=1e-9),
    )
    d = invert_transform(T_true) @ res.transformation
    assert np.linalg.norm(d[:3, 3]) < 0.3  # (ICP on the whole uncropped scan: ~0.13 mm)
    assert np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1))) < 0.2
