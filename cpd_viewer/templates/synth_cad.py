"""CAD-like mesh files of a synthetic fastener family: what a user would export from STEP.

For tests and the shipped templates: the nominal fastener of a :class:`FastenerConfig` at 0
degrees (``make_fastener(None, cfg).state(0).meshes``), written one file per CAD part in a
*CAD frame* of your choice (``T_cad_template``) and units, so a template can be built from the
files alone, as a user would (``cpd-viewer template --cad ...``). The clip is re-tessellated as
a CAD export would be (``tube_segments`` around, one ring per ``ring_step_mm``), much coarser
than the scanner's own tube.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from cpd_viewer.atomic import write_bytes
from cpd_viewer.types import Transform

from .meshes import UNITS_MM, concatenate, transformed

CAD_FILES: dict[str, tuple[str, ...]] = {
    "bolt": ("bolt",),
    "washer": ("washer",),
    "base_plate": ("base_plate",),
    "insulation_block": ("insulation_block",),
    "rail": ("rail",),
}
"""CAD part -> the synthetic scene's parts it is made of (the clip is written separately)."""


def export_meshes(
    fastener_cfg,
    out_dir: str | os.PathLike[str],
    *,
    T_cad_template: Transform | None = None,
    units: str = "mm",
    fmt: str = "stl",
    tube_segments: int = 48,
    ring_step_mm: float = 1.0,
) -> dict[str, Path]:
    """Write the nominal fastener's CAD parts (bolt, washer when separate, base plate,
    insulation block, rail, clip) as mesh files.

    Args:
        fastener_cfg: The family (``synth.FastenerConfig``; e.g. ``world("hex-flange").fastener``).
        out_dir: Directory (created).
        T_cad_template: (4, 4) pose of the template frame in the CAD frame (mm; None: identity).
        units: Units of the files (``meshes.UNITS_MM``).
        fmt: trimesh export type: ``stl``, ``ply``, ``obj``, ``glb`` (glTF is metres by
            definition: ``units`` must be 'm').
        tube_segments: Vertices around the clip's bar.
        ring_step_mm: Spacing of the clip's rings along its centerline.

    Returns:
        Part name -> file.
    """
    from cpd_viewer.synth import geometry as g
    from cpd_viewer.synth.scanner import make_fastener

    if fmt == "glb" and units != "m":
        raise ValueError("glTF/GLB files are in metres: use units='m'")
    st = make_fastener(None, fastener_cfg).state(0.0, "tighten")
    T = np.eye(4) if T_cad_template is None else np.asarray(T_cad_template, float)
    scale = 1.0 / UNITS_MM[units]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    step = max(1, round(ring_step_mm / float(fastener_cfg.centerline_step_mm)))
    cl = st.centerline[::step]
    if len(st.centerline) and not np.allclose(cl[-1], st.centerline[-1]):
        cl = np.vstack([cl, st.centerline[-1]])
    side, caps = g.tube_meshes(cl, st.rod_radius_mm, tube_segments)
    meshes = {name: [m for p in parts for m in st.meshes.get(p, [])] for name, parts in CAD_FILES.items()}
    meshes["clip"] = [side, caps]
    files: dict[str, Path] = {}
    for name, ms in meshes.items():
        if not ms:
            continue
        mesh = transformed(concatenate(ms), T)
        mesh = trimesh.Trimesh(np.asarray(mesh.vertices) * scale, np.asarray(mesh.faces), process=False)
        f = out / f"{name}.{fmt}"
        data: Any = mesh.export(file_type=fmt)
        write_bytes(f, data.encode("utf-8") if isinstance(data, str) else data)
        files[name] = f
    return files


__all__ = ["CAD_FILES", "export_meshes"]
