"""Regions of the template frame: what the crop stage removes, where the bolt-top plane is fitted.

A template describes each removal region in the shape of the part it covers (template frame, mm):

=============  =====================================================================================
``box``        axis-aligned box ``min``/``max`` (the paper's AABB; every legacy template entry)
``obox``       oriented box: ``center``, ``half_extents``, ``yaw_deg``/``pitch_deg``/``roll_deg``
               (R = Rz(yaw) Ry(pitch) Rx(roll)) or a 3 x 3 ``rotation``
``cylinder``   ``center`` (x, y), ``radius``, ``z`` = [z0, z1]: a bolt head, a washer, a flange
               (optionally ``axis`` (3,) and ``center`` (x, y, z) for a tilted one)
``halfspace``  the points with ``normal . p <= offset`` (a sloped rail foot is one plane),
               optionally limited to a ``within`` box
``near_part``  points within ``distance_mm`` of a template part's surface points (``part``)
=============  =====================================================================================

Each region answers ``contains(p)`` for template-frame points, has an axis-aligned bounding box
(``min``/``max``: what old code that knows only boxes draws) and ``edges()`` for an exact
wireframe. ``region_from_json`` reads an entry; entries without a ``type`` are boxes, so every
older template loads unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import numpy.typing as npt

from cpd_viewer.types import Points

Segments = npt.NDArray[np.float64]
"""(S, 2, 3) line segments (template frame, mm)."""


def _vec(value: Any, n: int, what: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (n,) or not np.isfinite(arr).all():
        raise ValueError(f"{what} must be {n} finite numbers, got {value!r}")
    return arr


def _rpy(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    cy, sy = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    cp, sp = math.cos(math.radians(pitch_deg)), math.sin(math.radians(pitch_deg))
    cr, sr = math.cos(math.radians(roll_deg)), math.sin(math.radians(roll_deg))
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1.0]])
    ry = np.array([[cp, 0, sp], [0, 1.0, 0], [-sp, 0, cp]])
    rx = np.array([[1.0, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


_BOX_EDGES = ((0, 1), (0, 2), (0, 4), (1, 3), (1, 5), (2, 3), (2, 6), (3, 7), (4, 5), (4, 6), (5, 7), (6, 7))


def _cuboid_edges(corners: np.ndarray) -> Segments:
    """The 12 edges of a cuboid from its 8 corners in (x, y, z) binary order."""
    return np.array([[corners[a], corners[b]] for a, b in _BOX_EDGES])


@dataclass(frozen=True)
class Region:
    """Base class: a named region of the template frame."""

    name: str
    kind: ClassVar[str] = ""

    @property
    def min(self) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    @property
    def max(self) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def contains(self, p: Points) -> npt.NDArray[np.bool_]:  # pragma: no cover - abstract
        """(N,) bool: which template-frame points ``p`` (N, 3) lie inside."""
        raise NotImplementedError

    def grown(self, margin_mm: float) -> Region:  # pragma: no cover - abstract
        """The region grown by ``margin_mm`` on every side (shrunk when negative)."""
        raise NotImplementedError

    def edges(self) -> Segments:  # pragma: no cover - abstract
        """(S, 2, 3) wireframe segments (template frame)."""
        raise NotImplementedError

    def to_json(self) -> dict[str, Any]:  # pragma: no cover - abstract
        raise NotImplementedError

    def volume_mm3(self) -> float:
        """Volume of the bounding box (the crop stage tests the largest regions first)."""
        return float(np.prod(np.maximum(self.max - self.min, 0.0)))


@dataclass(frozen=True)
class Box(Region):
    """Axis-aligned box ``min`` .. ``max``."""

    lo: np.ndarray = field(default_factory=lambda: np.zeros(3))
    hi: np.ndarray = field(default_factory=lambda: np.ones(3))
    kind: ClassVar[str] = "box"

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.lo, float), np.asarray(self.hi, float)
        if lo.shape != (3,) or hi.shape != (3,) or not (lo < hi).all():
            raise ValueError(f"box {self.name!r}: min {lo.tolist()} must be < max {hi.tolist()} in x, y and z")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    @property
    def min(self) -> np.ndarray:
        return self.lo

    @property
    def max(self) -> np.ndarray:
        return self.hi

    def contains(self, p: Points) -> npt.NDArray[np.bool_]:
        return np.all((p >= self.lo) & (p <= self.hi), axis=1)

    def grown(self, margin_mm: float) -> Box:
        return Box(self.name, self.lo - margin_mm, self.hi + margin_mm)

    def corners(self) -> np.ndarray:
        """(8, 3) corners."""
        lo, hi = self.lo, self.hi
        return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])

    def edges(self) -> Segments:
        return _cuboid_edges(self.corners())

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "min": self.lo.tolist(), "max": self.hi.tolist()}


@dataclass(frozen=True)
class OrientedBox(Region):
    """A box of ``half_extents`` about ``center``, rotated by ``rotation`` (template frame)."""

    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    half_extents: np.ndarray = field(default_factory=lambda: np.ones(3))
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    kind: ClassVar[str] = "obox"

    def __post_init__(self) -> None:
        c = _vec(self.center, 3, f"obox {self.name!r} center")
        h = _vec(self.half_extents, 3, f"obox {self.name!r} half_extents")
        R = np.asarray(self.rotation, float)
        if (h <= 0).any():
            raise ValueError(f"obox {self.name!r}: half_extents must be > 0, got {h.tolist()}")
        if R.shape != (3, 3) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError(f"obox {self.name!r}: rotation must be a proper 3 x 3 rotation matrix")
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "half_extents", h)
        object.__setattr__(self, "rotation", R)

    def _corners(self) -> np.ndarray:
        s = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
        return self.center + (s * self.half_extents) @ self.rotation.T

    @property
    def min(self) -> np.ndarray:
        return self._corners().min(axis=0)

    @property
    def max(self) -> np.ndarray:
        return self._corners().max(axis=0)

    def contains(self, p: Points) -> npt.NDArray[np.bool_]:
        local = (np.asarray(p, float) - self.center) @ self.rotation
        return np.all(np.abs(local) <= self.half_extents, axis=1)

    def grown(self, margin_mm: float) -> OrientedBox:
        return OrientedBox(self.name, self.center, self.half_extents + margin_mm, self.rotation)

    def edges(self) -> Segments:
        return _cuboid_edges(self._corners())

    def to_json(self) -> dict[str, Any]:
        return {
            "type": "obox",
            "name": self.name,
            "center": self.center.tolist(),
            "half_extents": self.half_extents.tolist(),
            "rotation": self.rotation.tolist(),
        }


@dataclass(frozen=True)
class Cylinder(Region):
    """A solid cylinder of ``radius`` about the axis through ``center`` along ``axis``, between
    the axial coordinates ``z0`` and ``z1`` (measured along ``axis`` from ``center``; for the
    default axis +z and a centre at z = 0 they are template heights)."""

    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    radius: float = 1.0
    z0: float = 0.0
    z1: float = 1.0
    axis: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    kind: ClassVar[str] = "cylinder"

    def __post_init__(self) -> None:
        c = np.asarray(self.center, float)
        if c.shape == (2,):
            c = np.array([c[0], c[1], 0.0])
        c = _vec(c, 3, f"cylinder {self.name!r} center")
        a = _vec(self.axis, 3, f"cylinder {self.name!r} axis")
        if np.linalg.norm(a) < 1e-9:
            raise ValueError(f"cylinder {self.name!r}: axis must not be zero")
        if not (self.radius > 0 and math.isfinite(self.radius)):
            raise ValueError(f"cylinder {self.name!r}: radius must be > 0, got {self.radius}")
        if not self.z0 < self.z1:
            raise ValueError(f"cylinder {self.name!r}: z must be [z0, z1] with z0 < z1, got [{self.z0}, {self.z1}]")
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "axis", a / np.linalg.norm(a))
        object.__setattr__(self, "radius", float(self.radius))
        object.__setattr__(self, "z0", float(self.z0))
        object.__setattr__(self, "z1", float(self.z1))

    def _frame(self) -> tuple[np.ndarray, np.ndarray]:
        a = self.axis
        u = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        return u, np.cross(a, u)

    def _rim(self, n: int = 48) -> tuple[np.ndarray, np.ndarray]:
        u, v = self._frame()
        t = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
        ring = self.radius * (np.cos(t)[:, None] * u + np.sin(t)[:, None] * v)
        return self.center + self.z0 * self.axis + ring, self.center + self.z1 * self.axis + ring

    @property
    def min(self) -> np.ndarray:
        lo, hi = self._rim(96)
        return np.minimum(lo.min(axis=0), hi.min(axis=0))

    @property
    def max(self) -> np.ndarray:
        lo, hi = self._rim(96)
        return np.maximum(lo.max(axis=0), hi.max(axis=0))

    def contains(self, p: Points) -> npt.NDArray[np.bool_]:
        d = np.asarray(p, float) - self.center
        h = d @ self.axis
        r2 = np.einsum("ij,ij->i", d, d) - h * h
        return (h >= self.z0) & (h <= self.z1) & (r2 <= self.radius * self.radius)

    def grown(self, margin_mm: float) -> Cylinder:
        return Cylinder(
            self.name, self.center, self.radius + margin_mm, self.z0 - margin_mm, self.z1 + margin_mm, self.axis
        )

    def edges(self) -> Segments:
        lo, hi = self._rim(48)
        segs = [
            np.stack([lo, np.roll(lo, -1, axis=0)], 1),
            np.stack([hi, np.roll(hi, -1, axis=0)], 1),
            np.stack([lo[::6], hi[::6]], 1),
        ]
        return np.concatenate(segs)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"type": "cylinder", "name": self.name}
        if np.allclose(self.axis, [0, 0, 1]) and abs(self.center[2]) < 1e-12:
            out["center"] = self.center[:2].tolist()
        else:
            out["center"] = self.center.tolist()
            out["axis"] = self.axis.tolist()
        out.update(radius=self.radius, z=[self.z0, self.z1])
        return out


@dataclass(frozen=True)
class HalfSpace(Region):
    """The points with ``normal . p <= offset`` (below the plane, for an upward normal), within
    the optional box ``within``."""

    normal: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    offset: float = 0.0
    within: Box | None = None
    kind: ClassVar[str] = "halfspace"

    def __post_init__(self) -> None:
        n = _vec(self.normal, 3, f"halfspace {self.name!r} normal")
        norm = float(np.linalg.norm(n))
        if norm < 1e-9:
            raise ValueError(f"halfspace {self.name!r}: normal must not be zero")
        if not math.isfinite(self.offset):
            raise ValueError(f"halfspace {self.name!r}: offset must be finite")
        object.__setattr__(self, "normal", n / norm)
        object.__setattr__(self, "offset", float(self.offset) / norm)

    @property
    def min(self) -> np.ndarray:
        return self.within.min if self.within is not None else np.full(3, -1e6)

    @property
    def max(self) -> np.ndarray:
        if self.within is None:
            return np.full(3, 1e6)
        hi = self.within.max.copy()
        n = self.normal
        if abs(n[2]) > 1e-6 and n[2] > 0:  # the plane's highest point over the box
            xy = np.array([[x, y] for x in (self.within.min[0], hi[0]) for y in (self.within.min[1], hi[1])])
            z_plane = (self.offset - xy @ n[:2]) / n[2]
            hi[2] = min(hi[2], float(z_plane.max()))
        return hi

    def contains(self, p: Points) -> npt.NDArray[np.bool_]:
        inside = np.asarray(p, float) @ self.normal <= self.offset
        if self.within is not None:
            inside &= self.within.contains(p)
        return inside

    def grown(self, margin_mm: float) -> HalfSpace:
        return HalfSpace(
            self.name,
            self.normal,
            self.offset + margin_mm,
            None if self.within is None else self.within.grown(margin_mm),
        )

    def edges(self) -> Segments:
        """The plane's outline clipped to ``within`` (its 4 corners over the box's x-y footprint
        when the plane is not vertical), or the box edges."""
        if self.within is None:
            c = self.offset * self.normal
            u = np.cross(self.normal, [1.0, 0.0, 0.0] if abs(self.normal[0]) < 0.9 else [0.0, 1.0, 0.0])
            u /= np.linalg.norm(u)
            v = np.cross(self.normal, u)
            q = [c + 100 * (a * u + b * v) for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
            return np.array([[q[i], q[(i + 1) % 4]] for i in range(4)])
        n = self.normal
        if abs(n[2]) < 1e-6:
            return self.within.edges()
        lo, hi = self.within.min, self.within.max
        xy = [(lo[0], lo[1]), (hi[0], lo[1]), (hi[0], hi[1]), (lo[0], hi[1])]
        top = [np.array([x, y, np.clip((self.offset - n[0] * x - n[1] * y) / n[2], lo[2], hi[2])]) for x, y in xy]
        bottom = [np.array([x, y, lo[2]]) for x, y in xy]
        segs = [[top[i], top[(i + 1) % 4]] for i in range(4)] + [[bottom[i], top[i]] for i in range(4)]
        return np.array(segs)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "type": "halfspace",
            "name": self.name,
            "normal": self.normal.tolist(),
            "offset": self.offset,
        }
        if self.within is not None:
            out["within"] = {"min": self.within.min.tolist(), "max": self.within.max.tolist()}
        return out


@dataclass(frozen=True)
class NearPart(Region):
    """Points within ``distance_mm`` of the surface points of a template part (``part``).

    Bind the part's points with :meth:`bound` (the template does, on load) before ``contains``.
    """

    part: str = ""
    distance_mm: float = 1.0
    points: np.ndarray | None = field(default=None, repr=False, compare=False)
    kind: ClassVar[str] = "near_part"

    def __post_init__(self) -> None:
        if not self.part:
            raise ValueError(f"near_part {self.name!r}: 'part' must name a template part")
        if not (self.distance_mm > 0 and math.isfinite(self.distance_mm)):
            raise ValueError(f"near_part {self.name!r}: distance_mm must be > 0, got {self.distance_mm}")

    def bound(self, parts: dict[str, Points]) -> NearPart:
        """This region with the named part's points attached."""
        if self.part not in parts:
            raise ValueError(f"near_part {self.name!r}: template has no part {self.part!r}")
        return NearPart(self.name, self.part, self.distance_mm, np.asarray(parts[self.part], float))

    def _pts(self) -> np.ndarray:
        if self.points is None or len(self.points) == 0:
            raise ValueError(f"near_part {self.name!r}: the part's points are not bound (Region.bound(parts))")
        return self.points

    @property
    def min(self) -> np.ndarray:
        return self._pts().min(axis=0) - self.distance_mm

    @property
    def max(self) -> np.ndarray:
        return self._pts().max(axis=0) + self.distance_mm

    def contains(self, p: Points) -> npt.NDArray[np.bool_]:
        p = np.asarray(p, float)
        out = np.zeros(len(p), bool)
        lo, hi = self.min, self.max
        cand = np.flatnonzero(np.all((p >= lo) & (p <= hi), axis=1))
        if len(cand):
            d, _ = _tree(self._pts()).query(p[cand], k=1, distance_upper_bound=self.distance_mm)
            out[cand] = np.isfinite(d)
        return out

    def grown(self, margin_mm: float) -> NearPart:
        return NearPart(self.name, self.part, max(self.distance_mm + margin_mm, 1e-3), self.points)

    def edges(self) -> Segments:
        return Box(self.name, self.min, self.max).edges()

    def to_json(self) -> dict[str, Any]:
        return {"type": "near_part", "name": self.name, "part": self.part, "distance_mm": self.distance_mm}


_TREES: dict[int, Any] = {}


def _tree(points: np.ndarray) -> Any:
    """A cKDTree over a part's points, kept while the array lives (parts are loaded once)."""
    from scipy.spatial import cKDTree

    key = id(points)
    hit = _TREES.get(key)
    if hit is None or hit[0] is not points:
        if len(_TREES) > 16:
            _TREES.clear()
        hit = _TREES[key] = (points, cKDTree(points))
    return hit[1]


REGION_TYPES: dict[str, type[Region]] = {c.kind: c for c in (Box, OrientedBox, Cylinder, HalfSpace, NearPart)}
"""JSON ``type`` -> region class."""


def region_from_json(d: Any, default_name: str = "region") -> Region:
    """A region from its template JSON entry (no ``type``: a box).

    Raises:
        ValueError: a malformed entry (the message names the region and the problem).
    """
    if not isinstance(d, dict):
        raise ValueError(f"region {default_name!r} must be an object, got {type(d).__name__}")
    kind = d.get("type", "box")
    name = str(d.get("name", default_name))
    try:
        if kind == "box":
            return Box(name, _vec(d["min"], 3, f"box {name!r} min"), _vec(d["max"], 3, f"box {name!r} max"))
        if kind == "obox":
            if "rotation" in d:
                R = np.asarray(d["rotation"], float)
            else:
                R = _rpy(float(d.get("yaw_deg", 0.0)), float(d.get("pitch_deg", 0.0)), float(d.get("roll_deg", 0.0)))
            return OrientedBox(name, d["center"], d["half_extents"], R)
        if kind == "cylinder":
            z = d["z"]
            if not isinstance(z, (list, tuple)) or len(z) != 2:
                raise ValueError(f"cylinder {name!r}: z must be [z0, z1]")
            return Cylinder(
                name,
                np.asarray(d["center"], float),
                float(d["radius"]),
                float(z[0]),
                float(z[1]),
                np.asarray(d.get("axis", [0.0, 0.0, 1.0]), float),
            )
        if kind == "halfspace":
            w = d.get("within")
            within = (
                None
                if w is None
                else Box(
                    f"{name}.within", _vec(w["min"], 3, f"{name} within.min"), _vec(w["max"], 3, f"{name} within.max")
                )
            )
            return HalfSpace(name, d["normal"], float(d["offset"]), within)
        if kind == "near_part":
            return NearPart(name, str(d["part"]), float(d["distance_mm"]))
    except KeyError as err:
        raise ValueError(f"{kind} {name!r}: missing field {err}") from None
    except (TypeError, ValueError) as err:
        if isinstance(err, ValueError) and str(err).startswith((f"{kind} {name!r}", "box", "region")):
            raise
        raise ValueError(f"{kind} {name!r}: {err}") from None
    raise ValueError(f"region {name!r}: unknown type {kind!r} (known: {', '.join(REGION_TYPES)})")


def contains_any(regions: tuple[Region, ...] | list[Region], p: Points) -> npt.NDArray[np.bool_]:
    """(N,) bool: inside at least one of ``regions``."""
    out = np.zeros(len(p), bool)
    for r in regions:
        rest = ~out
        if rest.any():
            out[rest] |= r.contains(p[rest])
    return out
