"""Crop regions that fit the parts: known answers per type, JSON round trips, the crop stage."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cpd_viewer.core.regions import Box, Cylinder, HalfSpace, NearPart, OrientedBox, region_from_json


def test_box_and_legacy_entries():
    b = region_from_json({"name": "bolt", "min": [-1, -2, -3], "max": [1, 2, 3]})
    assert isinstance(b, Box) and b.name == "bolt"
    assert b.contains(np.array([[0, 0, 0], [1.01, 0, 0], [1, 2, 3]])).tolist() == [True, False, True]
    assert region_from_json(json.loads(json.dumps(b.to_json()))).to_json() == b.to_json()
    assert b.edges().shape == (12, 2, 3)
    with pytest.raises(ValueError, match="min .* must be < max"):
        region_from_json({"min": [0, 0, 0], "max": [0, 1, 1]}, "bad")


def test_cylinder_about_the_bolt_axis():
    c = region_from_json({"type": "cylinder", "name": "bolt", "center": [1.0, 2.0], "radius": 5.0, "z": [10, 20]})
    assert isinstance(c, Cylinder)
    p = np.array([[1, 2, 15], [6, 2, 15], [6.01, 2, 15], [1, 2, 9.99], [4.5, 5.5, 20]])
    assert c.contains(p).tolist() == [True, True, False, False, True]
    np.testing.assert_allclose(c.min, [-4, -3, 10], atol=0.01)
    np.testing.assert_allclose(c.max, [6, 7, 20], atol=0.01)
    assert region_from_json(c.to_json()).to_json() == c.to_json()
    g = c.grown(1.0)
    assert g.radius == 6.0 and (g.z0, g.z1) == (9.0, 21.0)
    tilted = Cylinder("t", np.zeros(3), 1.0, -1.0, 1.0, np.array([1.0, 0, 0]))
    assert tilted.contains(np.array([[0.9, 0.5, 0.5], [0, 0, 1.2]])).tolist() == [True, False]


def test_halfspace_is_the_sloped_rail_foot_in_one_plane():
    # below z = 15 + 0.25 (y - 40), for y in [37, 90]
    slope = 0.25
    h = region_from_json(
        {
            "type": "halfspace",
            "name": "rail_foot",
            "normal": [0, -slope, 1.0],
            "offset": 15 - slope * 40,
            "within": {"min": [-100, 37, -40], "max": [100, 90, 40]},
        }
    )
    assert isinstance(h, HalfSpace)
    y = np.array([40.0, 60.0, 80.0])
    surface = 15 + slope * (y - 40)
    below = np.c_[np.zeros(3), y, surface - 0.01]
    above = np.c_[np.zeros(3), y, surface + 0.01]
    assert h.contains(below).all() and not h.contains(above).any()
    assert not h.contains(np.array([[0.0, 30.0, 0.0]])).any()  # outside `within`
    assert h.max[2] == pytest.approx(15 + slope * 50)  # the plane's highest point over the box
    assert region_from_json(h.to_json()).contains(below).all()
    assert h.edges().shape == (8, 2, 3)


def test_oriented_box_rotated_by_yaw():
    o = region_from_json(
        {"type": "obox", "name": "block", "center": [0, 0, 0], "half_extents": [10, 1, 1], "yaw_deg": 90}
    )
    assert isinstance(o, OrientedBox)
    assert o.contains(np.array([[0, 9.5, 0], [9.5, 0, 0]])).tolist() == [True, False]
    again = region_from_json(o.to_json())
    assert again.contains(np.array([[0, 9.5, 0]])).all()
    with pytest.raises(ValueError, match="rotation"):
        OrientedBox("x", np.zeros(3), np.ones(3), np.diag([1.0, 1.0, -1.0]))


def test_near_part_needs_its_part_and_measures_distance():
    pts = np.c_[np.linspace(0, 10, 101), np.zeros(101), np.zeros(101)]
    r = region_from_json({"type": "near_part", "name": "block", "part": "insulation_block", "distance_mm": 1.0})
    assert isinstance(r, NearPart)
    with pytest.raises(ValueError, match="not bound"):
        r.contains(np.zeros((1, 3)))
    with pytest.raises(ValueError, match="no part"):
        r.bound({"bolt": pts})
    b = r.bound({"insulation_block": pts})
    assert b.contains(np.array([[5, 0.99, 0], [5, 1.01, 0], [11.5, 0, 0]])).tolist() == [True, False, False]


def test_unknown_type_and_missing_fields_say_what():
    with pytest.raises(ValueError, match="unknown type 'sphere'"):
        region_from_json({"type": "sphere", "name": "s"})
    with pytest.raises(ValueError, match=r"cylinder 'c': missing field 'radius'"):
        region_from_json({"type": "cylinder", "name": "c", "center": [0, 0], "z": [0, 1]})


def test_crop_with_mixed_regions_equals_the_numpy_reference():
    from cpd_viewer.config import CropConfig
    from cpd_viewer.core.crop import classify_reference, crop

    g = np.arange(-20.0, 20.0 + 1e-9, 0.5)  # a lattice: dense enough that no point is isolated
    pts = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    T = np.eye(4)
    T[:3, 3] = [1.1, -2.3, 0.7]
    roi = Box("roi", np.full(3, -17.2), np.full(3, 17.2))
    regions = [
        Box("plate", np.array([-30, -30, -30.0]), np.array([30, 30, -12.0])),
        Cylinder("bolt", np.zeros(2), 6.0, 0.0, 30.0),
        HalfSpace("foot", np.array([0, -0.25, 1.0]), 4.0, Box("w", np.array([-30, 8, -30.0]), np.full(3, 30.0))),
    ]
    top = Cylinder("bolt_top", np.zeros(2), 4.0, 8.0, 16.0)
    res = crop(pts, T, roi, regions, top, CropConfig(voxel_size_mm=0.0, min_rod_points=10))
    rod, top_idx, removed, n_roi = classify_reference(pts, T, roi, regions, top)
    assert res.n_roi == n_roi and res.removed == removed
    # the crop then drops isolated points (a 1.5 mm voxel with one point): a few at the ROI's corners
    ours, ref = set(res.rod_index.tolist()), set(rod.tolist())
    assert ours <= ref and len(ref - ours) < 1e-4 * len(ref)
    assert len(res.bolt_top_points) == len(top_idx)
    assert removed["bolt"] > 0 and removed["foot"] > 0 and removed["plate"] > 0
