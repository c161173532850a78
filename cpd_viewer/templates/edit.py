"""Editing a template's regions by hand: a rigid move and a growth of one region (no file I/O).

What the app's Template tab does when a region's gizmo is dragged (or its numbers typed): the
region is moved by a rigid transform about its handle point, ``p' = R (p - handle) + handle +
t`` (template frame), and grown (or shrunk) by a margin, in its own shape:

* a box stays a box when not rotated, else becomes an oriented box;
* an oriented box, a cylinder: centre and axes move with it;
* a half-space: its plane moves (normal rotated, offset shifted); its ``within`` box is only
  translated (it stays axis-aligned);
* a near-part region follows its part and cannot be moved (grow it instead).

:func:`saved_version_dir` names where a new version of a template goes, so the old one stays.
"""

from __future__ import annotations

import os
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import numpy.typing as npt

from cpd_viewer.core.regions import (
    Box,
    Cylinder,
    HalfSpace,
    NearPart,
    OrientedBox,
    Region,
)


def handle_point(r: Region) -> np.ndarray:
    """(3,) where a region's gizmo sits (template frame): its centre."""
    if isinstance(r, OrientedBox):
        return r.center.copy()
    if isinstance(r, Cylinder):
        return r.center + 0.5 * (r.z0 + r.z1) * r.axis
    if isinstance(r, HalfSpace) and r.within is not None:
        c = 0.5 * (r.within.min + r.within.max)
        return c - (float(r.normal @ c) - r.offset) * r.normal  # on the plane, above the box's centre
    if isinstance(r, HalfSpace):
        return r.offset * r.normal
    return 0.5 * (np.asarray(r.min, float) + np.asarray(r.max, float))


def movable(r: Region) -> bool:
    """False for near-part regions (they follow their part)."""
    return not isinstance(r, NearPart)


def moved(r: Region, R: npt.ArrayLike | None = None, t: npt.ArrayLike | None = None, grow_mm: float = 0.0) -> Region:
    """``r`` rotated by ``R`` (3 x 3) about its handle point, translated by ``t`` (mm), then
    grown by ``grow_mm`` (negative shrinks).

    Raises:
        ValueError: A near-part region moved (it follows its part), or a region shrunk to nothing.
    """
    Rm = np.eye(3) if R is None else np.asarray(R, float)
    tv = np.zeros(3) if t is None else np.asarray(t, float)
    rotated = not np.allclose(Rm, np.eye(3), atol=1e-9)
    if np.any(tv != 0) or rotated:
        if not movable(r):
            raise ValueError(f"region {r.name!r} follows its part {getattr(r, 'part', '')!r}: grow it, do not move it")
        h = handle_point(r)
        if isinstance(r, Box):
            if rotated:
                out: Region = OrientedBox(r.name, h + tv, 0.5 * (r.max - r.min), Rm)
            else:
                out = Box(r.name, r.min + tv, r.max + tv)
        elif isinstance(r, OrientedBox):
            out = OrientedBox(r.name, r.center + tv, r.half_extents, Rm @ r.rotation)
        elif isinstance(r, Cylinder):
            out = Cylinder(r.name, Rm @ (r.center - h) + h + tv, r.radius, r.z0, r.z1, Rm @ r.axis)
        elif isinstance(r, HalfSpace):
            n = Rm @ r.normal
            within = None if r.within is None else Box(r.within.name, r.within.min + tv, r.within.max + tv)
            out = HalfSpace(r.name, n, float(n @ (h + tv)), within)
        else:  # pragma: no cover - every region type is above
            raise ValueError(f"region {r.name!r}: cannot move a {r.kind}")
    else:
        out = r
    return out.grown(grow_mm) if grow_mm else out


def with_region(template, index: int, region: Region, *, name: str | None = None):
    """``template`` with its removal region ``index`` replaced (index -1: the bolt-top region)."""
    if index == -1:
        return replace(template, bolt_top_box=region, name=name or template.name)
    regions = list(template.crop_boxes)
    regions[index] = region
    return replace(template, crop_boxes=tuple(regions), name=name or template.name)


def saved_version_dir(root: str | os.PathLike[str], name: str) -> Path:
    """A new directory ``root/<name>-v<N>`` (N one above the highest there): a new version never
    replaces an old one."""
    base = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._-") or "template"
    rootp = Path(root)
    n = 1
    if rootp.is_dir():
        for p in rootp.iterdir():
            m = re.fullmatch(re.escape(base) + r"-v(\d+)", p.name)
            if m:
                n = max(n, int(m.group(1)) + 1)
    return rootp / f"{base}-v{n}"


__all__ = ["handle_point", "movable", "moved", "saved_version_dir", "with_region"]
