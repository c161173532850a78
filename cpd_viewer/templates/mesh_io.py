"""Reading part meshes, frames and polylines for template building: the file edge of ``templates``.

``trimesh`` reads the meshes (PLY, STL, OBJ, OFF, GLB/glTF: what a CAD tool exports, e.g. from
STEP); a file with several bodies (a glTF scene, an OBJ with groups) gives each one, with its
scene transform applied. Every problem is one line naming the file (``TemplateError``).
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from cpd_viewer.errors import TemplateError
from cpd_viewer.types import Points, Transform, as_transform, transform_points

from .meshes import axis_mapping

MESH_SUFFIXES = (".ply", ".stl", ".obj", ".off", ".glb", ".gltf")
"""Mesh files ``--cad`` reads."""

_TRIMESH_UNITS = {
    "meters": "m",
    "meter": "m",
    "m": "m",
    "millimeters": "mm",
    "millimeter": "mm",
    "mm": "mm",
    "centimeters": "cm",
    "centimeter": "cm",
    "cm": "cm",
    "inches": "in",
    "inch": "in",
    "in": "in",
    "feet": "ft",
    "foot": "ft",
    "ft": "ft",
    "microns": "um",
    "um": "um",
}


def load_meshes(path: str | os.PathLike[str]) -> tuple[list[trimesh.Trimesh], str | None]:
    """The triangle meshes of one file, and the units the file declares (None when it does not;
    glTF/GLB are metres by definition).

    Raises:
        TemplateError: Missing, unreadable, or without triangles (one line naming the file).
    """
    p = Path(path)
    if not p.is_file():
        raise TemplateError(f"{p}: no such mesh file")
    if p.suffix.lower() not in MESH_SUFFIXES:
        raise TemplateError(f"{p}: not a mesh file (expected {' '.join(MESH_SUFFIXES)})")
    try:
        obj = trimesh.load(str(p), force=None, process=True)
    except Exception as err:  # trimesh raises many types on bad files
        raise TemplateError(f"{p}: cannot read the mesh ({type(err).__name__}: {err})") from err
    units = getattr(obj, "units", None)
    geoms = obj.dump(concatenate=False) if isinstance(obj, trimesh.Scene) else [obj]
    meshes = [g for g in geoms if isinstance(g, trimesh.Trimesh) and len(g.faces) > 0]
    if not meshes:
        raise TemplateError(f"{p}: no triangles in the file")
    for m in meshes:
        if not np.isfinite(np.asarray(m.vertices)).all():
            raise TemplateError(f"{p}: vertices contain NaN or inf")
    if units is None and p.suffix.lower() in (".glb", ".gltf"):
        units = "m"
    hint = _TRIMESH_UNITS.get(str(units).lower()) if units is not None else None
    return meshes, hint


def parse_cad_args(items: list[str]) -> dict[str, list[Path]]:
    """``["bolt=FILE", "clip=FILE", ...]`` -> part name -> files (a name may repeat).

    Raises:
        ValueError: An item without ``NAME=``.
    """
    out: dict[str, list[Path]] = {}
    for it in items:
        name, sep, f = it.partition("=")
        if not sep or not name.strip() or not f.strip():
            raise ValueError(f"--cad {it!r}: expected NAME=FILE, e.g. bolt=bolt.stl")
        out.setdefault(name.strip(), []).append(Path(f.strip()))
    return out


def load_frame(spec: str) -> tuple[Transform, str]:
    """A ``--frame`` value: ``(T_template_cad, description)``.

    Accepted: an axis mapping (``"x,-z,y"``: the CAD axes that become template x, y, z), 16
    numbers (a 4 x 4 ``T_template_cad``, row-major, comma or space separated; translation in
    mm), or a file holding either (``.json``: a 4 x 4 list, or ``{"T_template_cad": ...}``).

    Returns:
        (T, what): T is (4, 4) with the rotation (and, for a matrix, the translation in mm).

    Raises:
        TemplateError: A file that cannot be read; ValueError: not a frame.
    """
    s = spec.strip()
    if re.fullmatch(r"\s*[+-]?[xyzXYZ]\s*[,\s]\s*[+-]?[xyzXYZ]\s*[,\s]\s*[+-]?[xyzXYZ]\s*", s):
        T = np.eye(4)
        T[:3, :3] = axis_mapping(s)
        return T, f"axis mapping {s}"
    p = Path(s)
    if p.is_file():
        try:
            text = p.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as err:
            raise TemplateError(f"{p}: cannot read the frame ({err})") from err
        if p.suffix.lower() == ".json":
            try:
                data = json.loads(text)
            except json.JSONDecodeError as err:
                raise TemplateError(f"{p}: not valid JSON ({err})") from err
            if isinstance(data, dict):
                data = data.get("T_template_cad", data.get("matrix"))
            try:
                return as_transform(np.asarray(data, float), f"{p}: T_template_cad"), f"4x4 from {p}"
            except (TypeError, ValueError) as err:
                raise TemplateError(f"{p}: {err}") from err
        s = text.strip()
        if re.fullmatch(r"[+-]?[xyzXYZ][,\s]+[+-]?[xyzXYZ][,\s]+[+-]?[xyzXYZ]", s):
            T = np.eye(4)
            T[:3, :3] = axis_mapping(s)
            return T, f"axis mapping {s} (from {p})"
    try:
        vals = [float(v) for v in re.split(r"[,\s]+", s) if v]
    except ValueError:
        raise ValueError(f"--frame {spec!r}: expected an axis mapping like 'x,-z,y', 16 numbers or a file") from None
    if len(vals) != 16:
        raise ValueError(f"--frame {spec!r}: a 4 x 4 matrix needs 16 numbers, got {len(vals)}")
    return as_transform(np.asarray(vals).reshape(4, 4), "--frame"), "4x4 T_template_cad"


def load_polyline(path: str | os.PathLike[str]) -> Points:
    """An ordered polyline (the nominal clip centerline) in its file's own coordinates, from any
    point file ``load_scan`` reads (PLY, CSV/XYZ, NPY, ...; the points' order is the line's).

    Raises:
        ScanLoadError / TemplateError: Unreadable, or fewer than 2 points.
    """
    from cpd_viewer.io import load_scan

    pts = np.asarray(load_scan(path, units="mm").points, float)  # no unit conversion here
    if len(pts) < 2:
        raise TemplateError(f"{path}: a centerline needs at least 2 points")
    return pts


@dataclass(frozen=True)
class Assembly:
    """CAD parts taken to the template frame (mm), and how."""

    parts: dict[str, list[trimesh.Trimesh]]
    """Part name -> meshes, template frame, mm."""
    scale_to_mm: dict[str, float]
    """Each part's file units -> mm."""
    T_template_cad: Transform
    """(4, 4) applied to the CAD coordinates after their conversion to mm."""
    meta: dict[str, Any]

    def to_template(self, p_cad: Points, scale_to_mm: float) -> Points:
        """Points in CAD coordinates (file units) into the template frame."""
        return transform_points(self.T_template_cad, np.asarray(p_cad, float) * scale_to_mm)


def load_assembly(
    files: dict[str, list[Path]],
    *,
    units: str | None = None,
    frame: str | None = None,
    origin: str | None = None,
) -> Assembly:
    """Read the CAD parts and take them to the template frame.

    Args:
        files: Part name -> mesh files (``parse_cad_args``).
        units: The files' units (``meshes.UNITS_MM``); None: each file's own (glTF: metres),
            else detected from the extent of those that declare none (``meshes.detect_units``).
        frame: ``load_frame`` text (None: the files are in the template frame's axes).
        origin: ``"auto"`` (the bolt axis at the plate's seating face: ``meshes.find_origin``),
            ``"keep"`` (the frame's translation as given) or ``"X,Y,Z"`` (the template origin
            in CAD coordinates, file units). None: keep for a 4 x 4 frame, auto otherwise.

    Raises:
        TemplateError: A file that cannot be read; ValueError: bad units, frame or origin.
    """
    from .meshes import UNITS_MM, detect_units, find_origin, rotation_deg, transformed

    raw: dict[str, list[tuple[trimesh.Trimesh, str | None, Path]]] = {}
    for name, paths in files.items():
        for f in paths:
            ms, hint = load_meshes(f)
            raw.setdefault(name, []).extend((m, hint, f) for m in ms)
    if units is not None and units != "auto":
        if units not in UNITS_MM:
            raise ValueError(f"--cad-units: unknown units {units!r} (known: {', '.join(UNITS_MM)})")
        decided = {f: (units, "given") for lst in raw.values() for _, _, f in lst}
    else:
        undeclared = [m for lst in raw.values() for m, h, _ in lst if h is None]
        auto = detect_units(undeclared, where="CAD meshes") if undeclared else None
        decided = {}
        for lst in raw.values():
            for _, h, f in lst:
                decided[f] = (h, "from the file") if h is not None else (auto.units, auto.reason)  # type: ignore[union-attr]
    T, what = (np.eye(4), "identity (the files use the template frame's axes)") if frame is None else load_frame(frame)
    mode = origin or ("keep" if frame is not None and not what.startswith("axis") else "auto")
    scale = {str(f): UNITS_MM[u] for f, (u, _) in decided.items()}
    rotated = {n: [transformed(m, T, UNITS_MM[decided[f][0]]) for m, _, f in lst] for n, lst in raw.items()}
    meta: dict[str, Any] = {
        "files": {n: [str(f) for _, _, f in lst] for n, lst in raw.items()},
        "units": {str(f): {"units": u, "why": why} for f, (u, why) in decided.items()},
        "frame": what,
    }
    shift = np.zeros(3)
    if mode == "auto":
        if "bolt" not in rotated or "base_plate" not in rotated:
            raise ValueError("--origin auto needs the bolt and base_plate meshes")
        try:
            o, info = find_origin(rotated["bolt"], rotated["base_plate"])
        except ValueError as err:
            raise ValueError(
                f"--origin auto: the bolt or base plate has {err}; the template's +z must be "
                "the CAD's up (give --frame)"
            ) from None
        shift = -o
        meta["origin"] = {"mode": "auto: the bolt's flat top centre at the base plate's seating face", **info}
    elif mode == "keep":
        meta["origin"] = {"mode": "keep: the frame's translation"}
    else:
        try:
            xyz = np.array([float(v) for v in re.split(r"[,\s]+", mode.strip()) if v])
        except ValueError:
            xyz = np.zeros(0)
        if xyz.shape != (3,):
            raise ValueError(f"--origin {mode!r}: expected auto, keep or X,Y,Z (CAD coordinates)")
        s0 = UNITS_MM[next(iter(decided.values()))[0]]
        shift = -(T[:3, :3] @ (xyz * s0) + T[:3, 3])
        meta["origin"] = {"mode": f"given: {xyz.tolist()} (CAD coordinates)"}
    T_final = T.copy()
    T_final[:3, 3] += shift
    parts = {n: [transformed(m, _translation(shift)) for m in ms] for n, ms in rotated.items()}
    meta["T_template_cad"] = np.round(T_final, 9).tolist()
    meta["rotation_deg"] = round(rotation_deg(T[:3, :3]), 6)
    return Assembly(parts, scale, T_final, meta)


def _translation(t: np.ndarray) -> Transform:
    T = np.eye(4)
    T[:3, 3] = t
    return T


__all__ = ["MESH_SUFFIXES", "Assembly", "load_assembly", "load_frame", "load_meshes", "load_polyline", "parse_cad_args"]
