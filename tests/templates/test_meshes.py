"""CAD meshes to the template frame: axis mappings, units, the origin from the parts, surface samples."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from cpd_viewer.templates.meshes import (
    axis_mapping,
    detect_units,
    find_origin,
    flat_top,
    seating_height,
    surface_samples,
    transformed,
)
from cpd_viewer.types import make_transform, rotation_about


def test_axis_mapping_is_the_rotation_it_names():
    R = axis_mapping("x,-z,y")  # template x = CAD x, template y = -CAD z, template z = CAD y
    assert np.allclose(R @ [0, 1, 0], [0, 0, 1]) and np.allclose(R @ [0, 0, 1], [0, -1, 0])
    assert np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(axis_mapping("+X +Y +Z"), np.eye(3))
    with pytest.raises(ValueError, match="mirror"):
        axis_mapping("x,y,-z")
    with pytest.raises(ValueError, match="once"):
        axis_mapping("x,x,z")
    with pytest.raises(ValueError, match="three signed"):
        axis_mapping("x,y")


def test_units_from_the_file_or_the_extent():
    plate = trimesh.creation.box((0.18, 0.3, 0.016))
    assert detect_units([plate]).units == "m"
    assert detect_units([transformed(plate, np.eye(4), 1000.0)]).units == "mm"
    assert detect_units([plate], hint="in").scale_to_mm == 25.4
    with pytest.raises(ValueError, match="centimetres or inches"):
        detect_units([transformed(plate, np.eye(4), 100.0)])  # 30 units across: cm? inches?


def test_origin_is_the_bolt_axis_at_the_plate_top():
    """A bolt head and a plate moved off the origin: the origin found is the head's axis at the
    plate's seating face, whatever else the plate has (a rib higher than its top)."""
    head = trimesh.creation.cylinder(radius=18.0, height=14.0, sections=6)  # a hex prism
    head.apply_translation([0, 0, 48.0])
    plate = trimesh.creation.box((180, 300, 16))
    plate.apply_translation([0, 0, -8.0])
    rib = trimesh.creation.box((10, 300, 6))
    rib.apply_translation([80.0, 0, 3.0])
    T = make_transform(np.eye(3), [12.5, -7.25, 3.0])
    o, info = find_origin([transformed(head, T)], [transformed(plate, T), transformed(rib, T)])
    assert np.allclose(o, [12.5, -7.25, 3.0], atol=1e-6)
    assert info["bolt_top_z"] == pytest.approx(55.0)
    z, xy, area = flat_top([head])
    assert z == pytest.approx(55.0) and np.allclose(xy, 0, atol=1e-9) and area > 800
    assert seating_height([plate, rib]) == pytest.approx(0.0)


def test_surface_samples_lie_on_the_mesh_evenly():
    m = transformed(
        trimesh.creation.icosphere(subdivisions=3, radius=10.0),
        make_transform(rotation_about([1, 1, 0], 0.3), [1, 2, 3]),
    )
    p, n, _ = surface_samples(m, 0.5)
    assert abs(len(p) - m.area / 0.25) < 0.02 * len(p)
    d = np.linalg.norm(p - [1, 2, 3], axis=1)
    assert d.max() <= 10.0 + 1e-9 and d.min() > 9.8  # on the facets
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
    ps, ns, _ = surface_samples(m, 0.5, smooth_normals=True)
    radial = (ps - [1, 2, 3]) / np.linalg.norm(ps - [1, 2, 3], axis=1)[:, None]
    assert np.median(np.einsum("ij,ij->i", ns, radial)) > 0.9999  # smooth normals: the sphere's
    p2, _, _ = surface_samples(m, 0.5)
    assert np.array_equal(p, p2)  # deterministic
