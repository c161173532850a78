"""Worlds: named presets of the synthetic scanner (a fastener family, its tolerances, a camera).

Our simulator is one guess at the world. A method tuned on one preset proves little; the
evaluation runs every method on several worlds and across them (train on one, test on another).

Families (the geometry, :class:`FastenerConfig` fields ``head_shape``, ``washer``, ``clip_layout``):

=================  ===========================================================================
``wj8``            round screw-spike head (r 18 mm, flat top), separate flat washer (r 26), W1 clip
``hex-flange``     hex head (36 mm across flats, 30 degree top chamfer) with an integrated flange
                   (r 24, 3 mm), the 'w2' clip (legs wider apart, larger arch, shorter arms)
``hex-washer``     hex head with chamfer on a separate washer, W1 clip
=================  ===========================================================================

Tolerances (how fasteners of one family differ, and how they are scanned):

=================  ===========================================================================
``default``        what the project has used so far: clip free shape 0.05 mm RMS, lever ratio
                   1.0-1.1, residual arch gap 0-0.05 mm at 270 degrees, no preload, hysteresis
                   0.03-0.1 mm, pose tilt +-1 degree, noise 0.02-0.04 mm
``wide``           equally plausible and wider: free shape 0.2 mm RMS, free height +-0.5 mm,
                   bar radius +-0.15 mm, lever ratio 1.0-1.3, residual gap 0-0.5 mm (the
                   installation limit), preload 0-0.2 mm at 0 degrees, hysteresis 0.03-0.2 mm,
                   placement +-1.5 mm / +-1.5 degrees, pose tilt +-5 degrees, noise 0.02-0.06 mm
=================  ===========================================================================

Cameras: ``a`` (600 mm standoff, projector 120 mm to the side: the default) and ``b`` (480 mm,
projector 80 mm, a shorter lens: the same field of view from closer, more shadow, noisier).

A world's name is ``family/tolerances`` or ``family/tolerances/camera`` (camera ``a`` when left
out); :data:`PRESETS` names the ones the evaluation uses, ``default`` among them (exactly the
scanner's defaults). Any field can still be overridden (``synth --set``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

from cpd_viewer.synth.config import FastenerConfig, ScannerConfig

FAMILIES: dict[str, dict[str, Any]] = {
    "wj8": {},
    "hex-flange": {
        "head_shape": "hex",
        "head_radius_mm": 18.0,
        "head_chamfer_deg": 30.0,
        "head_height_mm": 15.0,
        "washer": "flange",
        "washer_outer_radius_mm": 24.0,
        "washer_thickness_mm": 3.0,
        "clip_layout": "w2",
    },
    "hex-washer": {"head_shape": "hex", "head_radius_mm": 18.0, "head_chamfer_deg": 30.0, "head_height_mm": 15.0},
}
"""Family -> FastenerConfig fields of its geometry."""

TOLERANCES: dict[str, dict[str, dict[str, Any]]] = {
    "default": {"fastener": {}, "scanner": {}},
    "wide": {
        "fastener": {
            "shape_variation_mm": 0.2,
            "free_height_tol_mm": 0.5,
            "rod_radius_tol_mm": 0.15,
            "arch_lambda_range": (1.0, 1.3),
            "arch_gap_at_max_range_mm": (0.0, 0.5),
            "preload_range_mm": (0.0, 0.2),
            "hysteresis_range_mm": (0.03, 0.2),
            "placement_tol_mm": 1.5,
            "placement_tol_deg": 1.5,
            "block_height_tol_mm": 0.3,
            "bolt_head_height_tol_mm": 0.3,
        },
        "scanner": {"pose_jitter_tilt_deg": 5.0, "noise_sigma_range_mm": (0.02, 0.06)},
    },
}
"""Tolerance set -> FastenerConfig / ScannerConfig field overrides."""

CAMERAS: dict[str, dict[str, Any]] = {
    "a": {},
    "b": {
        "standoff_mm": 480.0,
        "projector_baseline_mm": 80.0,
        "focal_px": 2000.0,
        "noise_sigma_range_mm": (0.03, 0.06),
    },
}
"""Camera -> ScannerConfig field overrides (applied after the tolerances)."""


@dataclass(frozen=True)
class World:
    """One synthetic world: what is built and how it is scanned."""

    name: str
    fastener: FastenerConfig = field(default_factory=FastenerConfig)
    scanner: ScannerConfig = field(default_factory=ScannerConfig)
    family: str = "wj8"
    """The fastener family (``FAMILIES``: ``wj8``, ``hex-flange``, ...)."""

    def with_scale(self, scale: float) -> World:
        """The same world at another camera resolution (``ScannerConfig.scale``)."""
        return replace(self, scanner=replace(self.scanner, scale=scale))


PRESETS: tuple[str, ...] = (
    "default",
    "wide",
    "hex-flange/default",
    "hex-flange/wide",
    "hex-washer/wide",
    "wj8/default/b",
)
"""The worlds the robustness evaluation runs on by default."""


def world(name: str, *, scale: float = 1.0) -> World:
    """The world named ``family[/tolerances[/camera]]`` (``default`` = ``wj8/default/a``;
    ``wide`` = ``wj8/wide/a``; a bare family has the default tolerances).

    Raises:
        ValueError: an unknown family, tolerance set or camera (the message lists the known ones).
    """
    full = {"default": "wj8/default/a", "wide": "wj8/wide/a"}.get(name, name)
    bits = full.split("/")
    if len(bits) == 1:
        bits.append("default")
    if len(bits) == 2:
        bits.append("a")
    if len(bits) != 3:
        raise ValueError(f"world {name!r}: expected family/tolerances[/camera], e.g. 'hex-flange/wide'")
    fam, tol, cam = bits
    if fam not in FAMILIES:
        raise ValueError(f"world {name!r}: unknown family {fam!r} (known: {', '.join(FAMILIES)})")
    if tol not in TOLERANCES:
        raise ValueError(f"world {name!r}: unknown tolerances {tol!r} (known: {', '.join(TOLERANCES)})")
    if cam not in CAMERAS:
        raise ValueError(f"world {name!r}: unknown camera {cam!r} (known: {', '.join(CAMERAS)})")
    fcfg = FastenerConfig(**{**FAMILIES[fam], **TOLERANCES[tol]["fastener"]})
    scfg = ScannerConfig(scale=scale, **{**TOLERANCES[tol]["scanner"], **CAMERAS[cam]})
    canonical = name if name in ("default", "wide") else "/".join(bits if cam != "a" else bits[:2])
    if canonical == "wj8/default":
        canonical = "default"
    elif canonical == "wj8/wide":
        canonical = "wide"
    return World(canonical, fcfg, scfg, fam)


def describe(w: World) -> dict[str, Any]:
    """The fields of ``w`` that differ from the scanner's defaults (for reports)."""
    from dataclasses import asdict

    base_f, base_s = asdict(FastenerConfig()), asdict(ScannerConfig(scale=w.scanner.scale))
    f, s = asdict(w.fastener), asdict(w.scanner)
    return {
        "name": w.name,
        "fastener": {k: v for k, v in f.items() if v != base_f[k]},
        "scanner": {k: v for k, v in s.items() if v != base_s[k]},
    }


__all__ = ["CAMERAS", "FAMILIES", "PRESETS", "TOLERANCES", "World", "describe", "world"]
