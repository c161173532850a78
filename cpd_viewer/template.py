"""Fastener templates: the parts' points, the crop boxes and the rod/thread constants.

Format: ``docs/design.md`` (``template.json`` + part PLY files, template frame, mm). Templates are
found by path (``assets/templates/wj8`` by default, resolved relative to the installed package),
never by the working directory.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cpd_viewer.core.regions import Box as Box
from cpd_viewer.core.regions import Region, region_from_json
from cpd_viewer.errors import TemplateError
from cpd_viewer.types import Points, Transform, as_points, as_transform

FORMAT = "cpd_viewer.template/1"
DEFAULT_TEMPLATE_DIR = Path(__file__).resolve().parent.parent / "assets" / "templates" / "wj8"
"""The WJ-8 template shipped with the repository."""


@dataclass(frozen=True)
class Template:
    """A fastener type: parts in the template frame, boxes, constants."""

    name: str
    rod_radius_mm: float
    thread_pitch_mm: float
    max_angle_deg: float
    nominal_T_scan_template: Transform
    parts: dict[str, Points]
    registration_parts: tuple[str, ...]
    roi: Box
    crop_boxes: tuple[Region, ...]
    """Removal regions (``core.regions``: boxes, cylinders, oriented boxes, half-spaces, near-part)."""
    bolt_top_box: Region
    """Where the bolt-top plane is fitted (a box or a cylinder)."""
    midpoint_gap: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    axis_part: str | None = None
    """The part with a flat round top centred on the template z axis (the bolt head): its centre
    gives the bolt axis in registration. JSON ``axis_part``; default 'bolt' when that part exists."""
    plane_part: str | None = None
    """The part whose top is the template's z = 0 plane (the base plate): height, tilt and, from
    its outline, the yaw. JSON ``plane_part``; default 'base_plate' when that part exists."""

    @property
    def registration_points(self) -> Points:
        """Union of the registration parts' points (template frame)."""
        return np.concatenate([self.parts[n] for n in self.registration_parts], axis=0)

    def to_json(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "name": self.name,
            "units": "mm",
            "frame": (
                "origin on the bolt axis at the base plate top; +z up the bolt axis; +x along the rail; "
                "+y towards the rail"
            ),
            "rod_radius_mm": self.rod_radius_mm,
            "thread_pitch_mm": self.thread_pitch_mm,
            "max_angle_deg": self.max_angle_deg,
            "nominal_T_scan_template": np.asarray(self.nominal_T_scan_template).tolist(),
            "parts": {n: f"{n}.ply" for n in self.parts},
            "registration_parts": list(self.registration_parts),
            **({"axis_part": self.axis_part} if self.axis_part else {}),
            **({"plane_part": self.plane_part} if self.plane_part else {}),
            "roi": {"min": self.roi.min.tolist(), "max": self.roi.max.tolist()},
            "crop_boxes": [b.to_json() for b in self.crop_boxes],
            "bolt_top_box": _region_json(self.bolt_top_box),
            "midpoint_gap": self.midpoint_gap,
            **({"meta": self.meta} if self.meta else {}),
        }


def _region_json(r: Region) -> dict[str, Any]:
    d = r.to_json()
    if isinstance(r, Box) and r.name in ("bolt_top_box", "roi"):
        d.pop("name", None)
    return d


def _box(d: Any, name: str, where: str) -> Box:
    """An axis-aligned box entry (the ROI, legacy boxes); raises TemplateError."""
    try:
        return Box(d.get("name", name), np.asarray(d["min"], float), np.asarray(d["max"], float))
    except (KeyError, TypeError, AttributeError) as err:
        raise TemplateError(f"{where}: box {name!r} needs 'min' and 'max' lists of 3 numbers") from err
    except ValueError as err:
        raise TemplateError(f"{where}: {err}") from err


def _region(d: Any, name: str, where: str, parts: dict[str, Points]) -> Region:
    """Any region entry (``core.regions``; no ``type`` = a box), near-part regions bound to the
    template's parts; raises TemplateError naming the file and the region."""
    try:
        r = region_from_json(d, name)
        if hasattr(r, "bound"):
            r = r.bound(parts)
        return r
    except ValueError as err:
        raise TemplateError(f"{where}: {err}") from err


def load_template(path: str | os.PathLike[str] | None = None) -> Template:
    """Load a template directory (or its ``template.json``); None loads the shipped WJ-8."""
    from cpd_viewer.io import load_scan  # the only scan-file reader

    root = Path(path) if path is not None else DEFAULT_TEMPLATE_DIR
    jpath = root if root.suffix == ".json" else root / "template.json"
    if not jpath.is_file():
        raise TemplateError(
            f"{jpath}: no template.json (a template is a directory with template.json and part PLY files)"
        )
    try:
        spec = json.loads(jpath.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as err:
        raise TemplateError(f"{jpath}: not valid JSON ({err})") from err
    if spec.get("format") != FORMAT:
        raise TemplateError(f"{jpath}: format is {spec.get('format')!r}, expected {FORMAT!r}")
    if spec.get("units", "mm") != "mm":
        raise TemplateError(f"{jpath}: units must be 'mm'")
    try:
        parts: dict[str, Points] = {}
        for name, fname in spec["parts"].items():
            scan = load_scan(jpath.parent / fname, units="mm")
            parts[name] = scan.points
        reg = tuple(spec.get("registration_parts", list(parts)))
        missing = [n for n in reg if n not in parts]
        if missing:
            raise TemplateError(f"{jpath}: registration_parts {missing} are not in parts")
        axis_part = spec.get("axis_part", "bolt" if "bolt" in parts else None)
        plane_part = spec.get("plane_part", "base_plate" if "base_plate" in parts else None)
        for key, val in (("axis_part", axis_part), ("plane_part", plane_part)):
            if val is not None and val not in parts:
                raise TemplateError(f"{jpath}: {key} {val!r} is not in parts")
        T = as_transform(spec["nominal_T_scan_template"], "nominal_T_scan_template")
        tpl = Template(
            name=str(spec["name"]),
            rod_radius_mm=float(spec["rod_radius_mm"]),
            thread_pitch_mm=float(spec["thread_pitch_mm"]),
            max_angle_deg=float(spec.get("max_angle_deg", 270)),
            nominal_T_scan_template=T,
            parts=parts,
            registration_parts=reg,
            roi=_box(spec["roi"], "roi", str(jpath)),
            crop_boxes=tuple(
                _region(b, b.get("name", f"box{i}") if isinstance(b, dict) else f"box{i}", str(jpath), parts)
                for i, b in enumerate(spec["crop_boxes"])
            ),
            bolt_top_box=_region(spec["bolt_top_box"], "bolt_top_box", str(jpath), parts),
            midpoint_gap=dict(spec.get("midpoint_gap", {})),
            path=jpath.parent,
            meta=dict(spec.get("meta", {})),
            axis_part=axis_part,
            plane_part=plane_part,
        )
    except KeyError as err:
        raise TemplateError(f"{jpath}: missing field {err}") from err
    except ValueError as err:
        raise TemplateError(f"{jpath}: {err}") from err
    if tpl.rod_radius_mm <= 0 or tpl.thread_pitch_mm <= 0:
        raise TemplateError(f"{jpath}: rod_radius_mm and thread_pitch_mm must be > 0")
    return tpl


def save_template(tpl: Template, out_dir: str | os.PathLike[str]) -> Path:
    """Write ``tpl`` as a template directory, atomically (a temporary directory, then rename).

    The template owns ``template.json`` and its part files; anything else already in the
    directory (its source meshes, a check report, older versions) is carried over."""
    import shutil

    from cpd_viewer.io import write_ply

    out = Path(out_dir)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        for name, pts in tpl.parts.items():
            write_ply(tmp / f"{name}.ply", as_points(pts, name))
        (tmp / "template.json").write_text(json.dumps(tpl.to_json(), indent=2) + "\n", encoding="utf-8")
        if out.exists():
            owned = {"template.json", *(f"{n}.ply" for n in tpl.parts)} | _part_files(out)
            for entry in out.iterdir():  # copied, not moved: a failure below leaves `out` whole
                if entry.name not in owned and not (tmp / entry.name).exists():
                    if entry.is_dir() and not entry.is_symlink():
                        shutil.copytree(entry, tmp / entry.name, symlinks=True)
                    else:
                        shutil.copy2(entry, tmp / entry.name, follow_symlinks=False)
            backup = out.with_name(f".{out.name}.old")
            os.replace(out, backup)
            os.replace(tmp, out)
            shutil.rmtree(backup, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _part_files(root: Path) -> set[str]:
    """The part files an existing template directory's ``template.json`` names (empty if none)."""
    try:
        spec = json.loads((root / "template.json").read_text(encoding="utf-8"))
        return {str(f) for f in spec.get("parts", {}).values()}
    except (OSError, ValueError, AttributeError):
        return set()
