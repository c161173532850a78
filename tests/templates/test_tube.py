"""The clip's tube fit (bar radius, nominal centerline) and the ordering of centerline pieces."""

from __future__ import annotations

import numpy as np
import pytest

from cpd_viewer.templates.tube import (
    chain_pieces,
    distance_to_polyline,
    fit_tube,
    order_polyline,
    resample,
)


@pytest.fixture(scope="module")
def clip(hexflange):
    """The hex-flange family's clip as a CAD export tessellates it (48 around, 1 mm rings) and its truth."""
    from cpd_viewer.synth import geometry as g
    from cpd_viewer.synth.scanner import make_fastener
    from cpd_viewer.templates.meshes import concatenate

    st = make_fastener(None, hexflange.fastener).state(0.0)
    side, caps = g.tube_meshes(st.centerline[::2], st.rod_radius_mm, 48)
    return concatenate([side, caps]), st.centerline, st.rod_radius_mm


def test_tube_fit_finds_the_bar_radius_and_the_centerline(clip):
    from cpd_viewer.templates.cad import clip_tube

    mesh, truth, r = clip
    fit = clip_tube([mesh])
    assert fit.radius_mm == pytest.approx(r, abs=0.02)  # the facets are 0.009 mm inside the tube
    assert fit.pieces == 1 and fit.line_fraction > 0.95
    d = distance_to_polyline(fit.centerline, truth)
    assert d.max() < 0.1 and np.median(d) < 0.02
    # it covers the clip from toe to toe (the end caps take ~a bar radius off each end)
    assert distance_to_polyline(truth, fit.centerline).max() < 1.5
    assert fit.centerline[0, 0] < fit.centerline[-1, 0]  # from the -x toe, as the WJ-8 template's
    step = np.linalg.norm(np.diff(fit.centerline, axis=0), axis=1)
    assert np.allclose(step, 1.0, atol=0.02)


def test_tube_fit_refuses_what_is_not_a_tube():
    import trimesh

    from cpd_viewer.templates.meshes import surface_samples

    box = trimesh.creation.box((100, 40, 20))
    p, n, _ = surface_samples(box, 1.0, smooth_normals=True)
    with pytest.raises(ValueError, match="not a tube"):
        fit_tube(p, n)


def _arc(c, r, a0, a1, n=200, z=0.0):
    t = np.linspace(a0, a1, n)
    return np.c_[c[0] + r * np.cos(t), c[1] + r * np.sin(t), np.full(n, z)]


def test_hidden_stretches_are_bridged_by_tangent_not_by_distance():
    """Two legs enter the washer 28 mm apart and the arch they join leaves it 52 mm ahead: the
    legs' ends are nearer each other than their continuations, the chaining still follows them."""
    leg_l = np.c_[np.full(60, -14.0), np.linspace(-80, -26, 60), np.zeros(60)]
    leg_r = np.c_[np.full(60, 14.0), np.linspace(-26, -80, 60), np.zeros(60)]
    arch = _arc((0.0, 26.0), 14.0, np.pi, 0.0)  # from (-14, 26) over (0, 40) to (14, 26)
    pieces = [leg_r, arch, leg_l[::-1]]  # any order and direction
    line, joins = chain_pieces(pieces)
    assert joins == 2
    ends = line[[0, -1], 1]
    assert np.allclose(sorted(ends), [-80, -80])  # the line runs leg - arch - leg
    ys = line[:, 1]
    assert ys.max() == pytest.approx(40.0, abs=0.1)
    # unordered points with the same gaps: one polyline, 1 mm apart
    rng = np.random.default_rng(0)
    pts = np.concatenate([leg_l, arch, leg_r])
    pts = pts[rng.permutation(len(pts))] + rng.normal(0, 0.05, pts.shape)
    poly, n_pieces = order_polyline(pts, voxel_mm=1.0, spacing_mm=1.0)
    assert n_pieces == 3
    assert distance_to_polyline(arch, poly).max() < 0.3
    assert np.allclose(sorted(poly[[0, -1], 1]), [-80, -80], atol=1.5)
    length = np.linalg.norm(np.diff(poly, axis=0), axis=1).sum()
    assert length == pytest.approx(54 * 2 + np.pi * 14 + 2 * 52, rel=0.02)  # legs, arch, two bridges


def test_resample_keeps_the_ends_and_the_spacing():
    line = _arc((0, 0), 20.0, 0.0, np.pi / 2, 50)
    r = resample(line, 2.0)
    assert np.allclose(r[0], line[0]) and np.allclose(r[-1], line[-1])
    assert np.allclose(np.linalg.norm(np.diff(r, axis=0), axis=1), 2.0, atol=0.05)
