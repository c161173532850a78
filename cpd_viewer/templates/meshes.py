"""Part meshes for template building: frames, units, origin, surface samples (no file I/O).

A user's CAD parts arrive as triangle meshes (``trimesh.Trimesh``, read by
``templates.mesh_io``) in the CAD tool's frame and units. :func:`to_template_frame` brings them
to the template frame in millimetres (``docs/design.md``: origin on the bolt axis at the base
plate top, +z up the bolt axis, +x along the rail):

* **units**: given, or detected (:func:`detect_units`: the file's own metadata -- glTF/GLB is
  metres by definition -- else the assembly's extent: a rail fastener is 0.1-2 m across);
* **rotation**: a 4 x 4 ``T_template_cad`` (its translation in mm, applied after the unit
  conversion) or an axis mapping such as ``"x,-z,y"`` (the CAD axes that become template +x,
  +y, +z: a Y-up CAD export with the rail along its x);
* **origin**: given, or found (:func:`find_origin`): the bolt axis from the head's flat top
  (the centroid of its up-facing top faces: a round or hex head is symmetric about its axis) at
  the height of the base plate's seating surface (the up-facing plate faces of largest area).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import trimesh

from cpd_viewer.types import Points, Transform

UNITS_MM: dict[str, float] = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "um": 1e-3, "in": 25.4, "ft": 304.8}
"""Mesh units -> millimetres."""

METRES_BELOW = 5.0
MM_ABOVE = 50.0
"""Unit detection from the assembly's largest extent E: E < 5 is metres (a fastener with its
rail is 0.1-2 m), E > 50 millimetres; in between (centimetres or inches) it must be given."""


@dataclass(frozen=True)
class UnitsDecision:
    """Units of a set of meshes and why."""

    units: str
    scale_to_mm: float
    reason: str


def detect_units(meshes: list[trimesh.Trimesh], hint: str | None = None, *, where: str = "meshes") -> UnitsDecision:
    """The units of ``meshes`` (one assembly): ``hint`` (from the file: 'm' for glTF), else the extent.

    Raises:
        ValueError: The extent cannot tell (between ``METRES_BELOW`` and ``MM_ABOVE``): give the units.
    """
    if hint is not None:
        if hint not in UNITS_MM:
            raise ValueError(f"{where}: unknown units {hint!r} (known: {', '.join(UNITS_MM)})")
        return UnitsDecision(hint, UNITS_MM[hint], f"from the file: {hint}")
    v = np.concatenate([np.asarray(m.vertices, float) for m in meshes]) if meshes else np.zeros((0, 3))
    if len(v) == 0:
        raise ValueError(f"{where}: no vertices")
    extent = float(np.max(v.max(axis=0) - v.min(axis=0)))
    if extent < METRES_BELOW:
        return UnitsDecision("m", 1000.0, f"auto: largest extent {extent:.4g} < {METRES_BELOW:g} -> metres")
    if extent > MM_ABOVE:
        return UnitsDecision("mm", 1.0, f"auto: largest extent {extent:.4g} > {MM_ABOVE:g} -> millimetres")
    raise ValueError(
        f"{where}: largest extent {extent:.4g} could be centimetres or inches; give the units (--cad-units cm|in|...)"
    )


_AXIS = {"x": 0, "y": 1, "z": 2}


def axis_mapping(spec: str) -> npt.NDArray[np.float64]:
    """(3, 3) rotation ``R_template_cad`` from an axis mapping ``"x,-z,y"``: the CAD axes that
    become the template's +x, +y and +z (each a signed letter; together a proper rotation).

    Raises:
        ValueError: Not three signed axis letters, an axis used twice, or a mirror (det -1).
    """
    parts = [p.strip().lower() for p in re.split(r"[,\s]+", spec.strip()) if p.strip()]
    if len(parts) != 3 or not all(re.fullmatch(r"[+-]?[xyz]", p) for p in parts):
        raise ValueError(f"axis mapping {spec!r}: expected three signed CAD axes for template x, y, z, e.g. 'x,-z,y'")
    R = np.zeros((3, 3))
    for row, p in enumerate(parts):
        R[row, _AXIS[p[-1]]] = -1.0 if p.startswith("-") else 1.0
    if sorted(_AXIS[p[-1]] for p in parts) != [0, 1, 2]:
        raise ValueError(f"axis mapping {spec!r}: each of x, y, z must appear once")
    if np.linalg.det(R) < 0:
        raise ValueError(f"axis mapping {spec!r} is a mirror image (left-handed); flip the sign of one axis")
    return R


def transformed(mesh: trimesh.Trimesh, T: Transform, scale: float = 1.0) -> trimesh.Trimesh:
    """A copy of ``mesh`` with vertices ``T @ (scale * v)`` (faces, winding kept)."""
    v = np.asarray(mesh.vertices, float) * scale
    v = v @ np.asarray(T, float)[:3, :3].T + np.asarray(T, float)[:3, 3]
    return trimesh.Trimesh(v, np.asarray(mesh.faces), process=False)


def up_faces(mesh: trimesh.Trimesh, min_cos: float = 0.98) -> npt.NDArray[np.int64]:
    """Faces whose normal points up (+z) within ``acos(min_cos)``, with non-zero area."""
    n = np.asarray(mesh.face_normals)
    return np.flatnonzero((n[:, 2] >= min_cos) & (np.asarray(mesh.area_faces) > 1e-12))


def flat_top(meshes: list[trimesh.Trimesh], tol_mm: float = 0.3) -> tuple[float, npt.NDArray[np.float64], float]:
    """The highest up-facing flat face set of ``meshes`` (a bolt head's top): (height, (x, y)
    area-weighted centroid, area).

    Raises:
        ValueError: No up-facing faces.
    """
    cents, areas = [], []
    for m in meshes:
        f = up_faces(m)
        cents.append(np.asarray(m.triangles_center)[f])
        areas.append(np.asarray(m.area_faces)[f])
    c = np.concatenate(cents) if cents else np.zeros((0, 3))
    a = np.concatenate(areas) if areas else np.zeros(0)
    if not len(c):
        raise ValueError("no up-facing faces (is +z up?)")
    z = float(c[:, 2].max())
    sel = c[:, 2] > z - tol_mm
    w = a[sel]
    xy = (c[sel, :2] * w[:, None]).sum(axis=0) / w.sum()
    return float(np.average(c[sel, 2], weights=w)), xy, float(w.sum())


def seating_height(meshes: list[trimesh.Trimesh], bin_mm: float = 0.5) -> float:
    """Height of the largest up-facing area of ``meshes`` (a base plate's top): the area-weighted
    mean height of the faces in the height bin of most area.

    Raises:
        ValueError: No up-facing faces.
    """
    zs, areas = [], []
    for m in meshes:
        f = up_faces(m)
        zs.append(np.asarray(m.triangles_center)[f, 2])
        areas.append(np.asarray(m.area_faces)[f])
    z = np.concatenate(zs) if zs else np.zeros(0)
    a = np.concatenate(areas) if areas else np.zeros(0)
    if not len(z):
        raise ValueError("no up-facing faces (is +z up?)")
    b = np.floor((z - z.min()) / bin_mm).astype(np.int64)
    best = int(np.argmax(np.bincount(b, weights=a)))
    sel = np.abs(b - best) <= 1
    return float(np.average(z[sel], weights=a[sel]))


def find_origin(bolt: list[trimesh.Trimesh], base_plate: list[trimesh.Trimesh]) -> tuple[np.ndarray, dict]:
    """The template origin in the meshes' (rotated, mm) frame: the bolt axis (centroid of the
    head's flat top) at the base plate's seating height.

    Returns:
        ((3,) origin, details for the template's meta).
    """
    z_top, xy, area = flat_top(bolt)
    z0 = seating_height(base_plate)
    return np.array([xy[0], xy[1], z0]), {
        "bolt_top_z": z_top - z0,
        "bolt_top_area_mm2": area,
        "plate_top_z": z0,
        "axis_xy": xy.tolist(),
    }


def surface_samples(
    mesh: trimesh.Trimesh, spacing_mm: float, seed: int = 0, *, smooth_normals: bool = False
) -> tuple[Points, npt.NDArray[np.float64], npt.NDArray[np.int64]]:
    """Random points on ``mesh``'s faces, about one per ``spacing_mm``^2 (deterministic).

    Args:
        smooth_normals: Interpolate the vertex normals across each face (the smooth surface a
            tessellated cylinder stands for) instead of the flat face normal.

    Returns:
        (points (N, 3), unit normals (N, 3), face index (N,)).
    """
    area = np.asarray(mesh.area_faces, float)
    total = float(area.sum())
    if total <= 0 or spacing_mm <= 0:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64)
    rng = np.random.default_rng(seed)
    # every face gets floor(area / s^2) points, the remainders by chance: even, unbiased
    expect = area / spacing_mm**2
    count = np.floor(expect).astype(np.int64) + (rng.random(len(area)) < expect % 1.0)
    face = np.repeat(np.arange(len(area)), count)
    tri = np.asarray(mesh.triangles, float)[face]
    u, v = rng.random(len(face)), rng.random(len(face))
    flip = u + v > 1.0
    u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
    p = tri[:, 0] + u[:, None] * (tri[:, 1] - tri[:, 0]) + v[:, None] * (tri[:, 2] - tri[:, 0])
    if smooth_normals:
        vn = np.asarray(mesh.vertex_normals, float)[np.asarray(mesh.faces)[face]]
        n = (1.0 - u - v)[:, None] * vn[:, 0] + u[:, None] * vn[:, 1] + v[:, None] * vn[:, 2]
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    else:
        n = np.asarray(mesh.face_normals, float)[face]
    return p, n, face


def concatenate(meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    """One mesh of several (vertices and faces appended)."""
    if len(meshes) == 1:
        return meshes[0]
    vs, fs, off = [], [], 0
    for m in meshes:
        vs.append(np.asarray(m.vertices, float))
        fs.append(np.asarray(m.faces, np.int64) + off)
        off += len(m.vertices)
    return trimesh.Trimesh(np.concatenate(vs), np.concatenate(fs), process=False)


def rotation_deg(R: npt.ArrayLike) -> float:
    """Angle of a rotation matrix (degrees)."""
    return math.degrees(math.acos(float(np.clip((np.trace(np.asarray(R)) - 1.0) / 2.0, -1.0, 1.0))))


__all__ = [
    "METRES_BELOW",
    "MM_ABOVE",
    "UNITS_MM",
    "UnitsDecision",
    "axis_mapping",
    "concatenate",
    "detect_units",
    "find_origin",
    "flat_top",
    "rotation_deg",
    "seating_height",
    "surface_samples",
    "transformed",
    "up_faces",
]
