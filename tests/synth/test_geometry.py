"""Meshes and the clip's centerline: closed, outward, smooth, exact enough."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cpd_viewer.synth import geometry as g


@pytest.mark.parametrize(
    "mesh",
    [
        g.box_mesh([0, 0, 0], [1, 2, 3]),
        g.prism_x_mesh(g.rail_pieces_yz()[0], -10, 10),
        g.prism_x_mesh(g.rail_pieces_yz()[2], -10, 10),
        g.annulus_mesh(12.5, 26, 0, 4),
        g.cylinder_mesh(18, 0, 14),
    ],
    ids=["box", "rail_foot", "rail_head", "washer", "bolt_head"],
)
def test_part_meshes_closed_and_outward(mesh):
    assert mesh.is_watertight
    assert mesh.is_winding_consistent
    assert mesh.volume > 0


def test_rail_profile_foot_slope_and_heights():
    foot, web, head = g.rail_pieces_yz()
    # edge at y = 40 from z = 4 to 15, top rising 1:4 towards the web
    assert [40.0, 4.0] in foot.tolist() and [40.0, 15.0] in foot.tolist()
    near_web = foot[np.argmin(np.abs(foot[:, 0] - (g.RAIL_WEB_Y - g.RAIL_WEB_HALF_MM)))]
    assert near_web[1] == pytest.approx(15 + (near_web[0] - 40) / 4)
    assert head[:, 1].max() == g.RAIL_HEAD_TOP_Z


@pytest.fixture(scope="module")
def centerline():
    ctrl, knots, slopes, names = g.clip_control_points(29.0)
    return g.clip_centerline(ctrl, knots, 0.5, z_slopes=slopes), ctrl, names


def test_centerline_uniform_arc_length_and_landmarks(centerline):
    cl, ctrl, names = centerline
    ds = np.diff(cl.s)
    assert ds.max() <= 0.5 and ds.min() > 0.498
    assert np.allclose(np.linalg.norm(cl.tangents, axis=1), 1.0)
    # toes near (+-62, 58), apex near (0, 36), symmetric nominal shape
    assert np.allclose(cl.points[0, :2], [-62.0, 61.5], atol=1e-6)
    apex = cl.points[np.argmin(np.abs(cl.s - cl.knot_s[names["apex"]]))]
    assert apex[:2] == pytest.approx([0.0, 36.0], abs=0.3)
    mirrored = cl.points[::-1] * [-1, 1, 1]
    assert np.abs(mirrored - cl.points).max() < 0.05


def test_centerline_is_c2_smooth(centerline):
    cl, _, _ = centerline
    # discrete curvature vector and its change per step stay small: no kinks
    t = cl.tangents
    kappa = np.linalg.norm(np.diff(t, axis=0), axis=1) / 0.5
    assert kappa.max() < 1 / 6.5  # curvature radius above the bar radius: the tube cannot fold
    assert np.abs(np.diff(kappa))[10:-10].max() < 0.01  # (the ends: one-sided tangents at the tips)


def test_inner_legs_level_under_washer(centerline):
    cl, _, _ = centerline
    p = cl.points
    under = (np.abs(np.abs(p[:, 0]) - 14.0) < 0.6) & (np.abs(p[:, 1]) < 20)
    assert under.sum() > 100
    assert np.ptp(p[under, 2]) < 1e-9


def test_height_profile_hits_knots_with_slopes_and_is_c2():
    ks = np.array([0.0, 10.0, 25.0])
    kz = np.array([1.0, 3.0, 2.0])
    kd = np.array([0.0, 0.3, -0.1])
    s = np.linspace(0, 25, 25001)
    z = g.height_profile(s, ks, kz, kd)
    h = s[1] - s[0]
    dz = np.gradient(z, h)
    d2 = np.gradient(dz, h)
    for k in range(3):
        i = int(round(ks[k] / h))
        assert z[i] == pytest.approx(kz[k])
        assert dz[i] == pytest.approx(kd[k], abs=1e-3)
        assert abs(d2[min(max(i, 2), len(s) - 3)]) < 1e-2  # zero curvature at the knots: C2 joins
    assert np.abs(np.diff(d2)).max() < 1e-3


def test_rotation_minimizing_frames_orthonormal_and_untwisted(centerline):
    cl, _, _ = centerline
    t = g.polyline_tangents(cl.points)
    n, b = g.rotation_minimizing_frames(cl.points, t)
    assert np.allclose(np.einsum("ij,ij->i", n, t), 0, atol=1e-9)
    assert np.allclose(np.linalg.norm(n, axis=1), 1) and np.allclose(np.linalg.norm(b, axis=1), 1)
    assert np.allclose(np.cross(t, n), b)
    # rotation-minimizing: consecutive normals turn only as much as the tangent does
    dn = np.linalg.norm(np.diff(n, axis=0), axis=1)
    dt = np.linalg.norm(np.diff(t, axis=0), axis=1)
    assert (dn <= dt + 1e-6).all()


def test_tube_mesh_volume_and_facet_error(centerline):
    cl, _, _ = centerline
    r, n = 6.5, 64
    side, caps = g.tube_meshes(cl.points, r, n)
    assert side.is_winding_consistent
    expected = math.pi * r * r * cl.length * math.sin(2 * math.pi / n) / (2 * math.pi / n)
    assert (side + caps).volume == pytest.approx(expected, rel=2e-3)  # closed by the caps, outward
    sagitta = r * (1 - math.cos(math.pi / n))
    assert sagitta < 0.01
    # ring vertices lie on the tube
    ring = side.vertices.reshape(len(cl.points), n, 3)
    d = np.linalg.norm(ring - cl.points[:, None, :], axis=2)
    assert np.allclose(d, r)
