"""The Pipeline tab: k and p sliders, the advanced parameters, run status, the distance profile
and the per-stage diagnostics.

The allowed range of every parameter is the config field's own (``config.field_spec``, from the
dataclass metadata that ``__post_init__`` and the CLI read too); ``PARAM_RANGES`` only narrows it
to a widget's practical span and gives the step.
"""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING, TypedDict

import numpy as np
import viser
import viser.uplot as vup

from cpd_viewer.config import PipelineConfig
from cpd_viewer.gui import panels
from cpd_viewer.gui.events import EventKind
from cpd_viewer.pipeline import STAGES

if TYPE_CHECKING:
    from cpd_viewer.gui.session import Session
    from cpd_viewer.pipeline import PipelineResult

PARAM_RANGES: dict[str, tuple[float | None, float | None, float]] = {
    "normals.k": (None, None, 1),
    "features.p": (100, 10_000, 100),
    "crop.voxel_size_mm": (None, 5.0, 0.05),
    "registration.scan_voxel_mm": (0.2, 10.0, 0.1),
    "centerline.rod_radius_mm": (1.0, 20.0, 0.1),
    "registration.max_correspondence_mm": (0.1, 20.0, 0.1),
    "registration.max_iterations": (None, 500, 1),
    "plane.threshold_mm": (0.01, 5.0, 0.01),
}
"""(min, max, step) of every pipeline parameter the GUI offers, keyed ``section.field``: the
widget's practical span *within* the config field's own range (``config.field_spec``, the one
source of what is allowed); None takes the field's bound (``normals.k``: its 3..64)."""


class _Range(TypedDict):
    """A number widget's ``min``/``max``/``step`` keyword arguments."""

    min: float
    max: float
    step: float


def _rng(key: str) -> _Range:
    from cpd_viewer.config import field_spec

    spec = field_spec(PipelineConfig, key)
    lo, hi, step = PARAM_RANGES[key]
    f_lo = spec.min + (step if spec.min_exclusive else 0) if spec.min is not None else None
    f_hi = spec.max - (step if spec.max_exclusive else 0) if spec.max is not None else None
    lo = f_lo if lo is None else (lo if f_lo is None else max(lo, f_lo))
    hi = f_hi if hi is None else (hi if f_hi is None else min(hi, f_hi))
    if lo is None or hi is None:
        raise ValueError(f"{key}: the GUI needs a bound the config field does not give")
    return {"min": lo, "max": hi, "step": step}


class PipelineTab:
    """The parameter widgets and what the last run says. The config itself is the session's."""

    def __init__(self, session: Session) -> None:
        self.s = session
        g = session.gui
        c = session.cfg
        u = session.user
        self.k_slider = g.add_slider("k (normals)", initial_value=c.normals.k, **_rng("normals.k"))
        self.p_slider = g.add_slider("p (features)", initial_value=c.features.p, **_rng("features.p"))
        with g.add_folder("Advanced", expand_by_default=False):
            self.voxel_num = g.add_number("Rod voxel (mm)", c.crop.voxel_size_mm, **_rng("crop.voxel_size_mm"))
            self.reg_method_dd = g.add_dropdown(
                "Registration",
                ("features", "icp"),
                initial_value=c.registration.method,
                hint="features: bolt axis + plate plane + plate outline (default); icp: yaw seeds + point-to-point ICP",
            )
            self.scan_voxel_num = g.add_number(
                "ICP scan voxel (mm)",
                c.registration.scan_voxel_mm,
                hint="icp method: the scan is thinned to this voxel",
                **_rng("registration.scan_voxel_mm"),
            )
            rr = c.centerline.rod_radius_mm or session.ws.template.rod_radius_mm
            self.radius_num = g.add_number("Rod radius (mm)", rr, **_rng("centerline.rod_radius_mm"))
            self.icp_dist_num = g.add_number(
                "ICP distance (mm)",
                c.registration.max_correspondence_mm,
                hint="fitness / RMSE correspondence distance; icp method: the final ICP stage's",
                **_rng("registration.max_correspondence_mm"),
            )
            self.icp_iter_num = g.add_number(
                "ICP iterations",
                c.registration.max_iterations,
                hint="icp method: iterations of each ICP stage",
                **_rng("registration.max_iterations"),
            )
            self.msac_num = g.add_number("MSAC threshold (mm)", c.plane.threshold_mm, **_rng("plane.threshold_mm"))
            self.reset_cfg_btn = g.add_button("Reset to workspace config", icon=viser.Icon.REFRESH)
            self.apply_cfg_btn = g.add_button(
                "Make this the workspace config",
                color="orange",
                icon=viser.Icon.DEVICE_FLOPPY,
                hint="Features, training and suggestions then use it (features are recomputed)",
            )
        self.status_md = g.add_markdown("")
        self.profile_plot = g.add_uplot(
            data=(np.zeros(2), np.zeros(2)),
            series=(vup.Series(label="rank"), vup.Series(label="distance (mm)", stroke="#9428bd", width=2)),
            scales={"x": vup.Scale(time=False), "y": vup.Scale(auto=True)},
            title="Sorted projection distances (features)",
            aspect=1.6,
        )
        with g.add_folder("Diagnostics", expand_by_default=True):
            self.diag_md = g.add_markdown(panels.diagnostics_markdown(None))
            self.stage_dd = g.add_dropdown("Stage details", STAGES, initial_value="registration")
            self.stage_md = g.add_markdown("")
        self.stage_dd.on_update(lambda e: u(self.show_stage))
        for h in self.param_widgets:
            h.on_update(lambda e: u(self.params_changed))
        self.reset_cfg_btn.on_click(lambda e: self.reset_config())
        self.apply_cfg_btn.on_click(lambda e: self.apply_config())

    @property
    def param_widgets(self) -> tuple:
        """Every widget that sets a pipeline parameter."""
        return (
            self.k_slider,
            self.p_slider,
            self.voxel_num,
            self.reg_method_dd,
            self.scan_voxel_num,
            self.radius_num,
            self.icp_dist_num,
            self.icp_iter_num,
            self.msac_num,
        )

    def config_from_widgets(self) -> PipelineConfig:
        """The session's config with every parameter widget's value (raises ValueError on a bad one)."""
        c = self.s.cfg
        rr = float(self.radius_num.value)
        tpl_r = self.s.ws.template.rod_radius_mm
        return replace(
            c,
            normals=replace(c.normals, k=int(self.k_slider.value)),
            features=replace(c.features, p=int(self.p_slider.value)),
            crop=replace(c.crop, voxel_size_mm=float(self.voxel_num.value)),
            registration=replace(
                c.registration,
                method=self.reg_method_dd.value,  # type: ignore[arg-type]  # viser types dropdown values str
                scan_voxel_mm=float(self.scan_voxel_num.value),
                max_correspondence_mm=float(self.icp_dist_num.value),
                max_iterations=int(self.icp_iter_num.value),
            ),
            centerline=replace(c.centerline, rod_radius_mm=None if abs(rr - tpl_r) < 1e-9 else rr),
            plane=replace(c.plane, threshold_mm=float(self.msac_num.value)),
        )

    def _ranged(self) -> list[tuple[str, object, str]]:
        """(PARAM_RANGES key, widget, label) of every ranged parameter widget."""
        return [
            ("normals.k", self.k_slider, "k (normals)"),
            ("features.p", self.p_slider, "p (features)"),
            ("crop.voxel_size_mm", self.voxel_num, "Rod voxel (mm)"),
            ("registration.scan_voxel_mm", self.scan_voxel_num, "ICP scan voxel (mm)"),
            ("centerline.rod_radius_mm", self.radius_num, "Rod radius (mm)"),
            ("registration.max_correspondence_mm", self.icp_dist_num, "ICP distance (mm)"),
            ("registration.max_iterations", self.icp_iter_num, "ICP iterations"),
            ("plane.threshold_mm", self.msac_num, "MSAC threshold (mm)"),
        ]

    def out_of_range(self) -> str | None:
        """The first widget value outside its range, as a message; None when all are in range.
        viser does not clamp what is typed into a number box."""
        for key, h, label in self._ranged():
            r = _rng(key)  # the widget's span with the config field's bounds (PARAM_RANGES may say None)
            lo, hi = r["min"], r["max"]
            try:
                v = float(h.value)  # type: ignore[attr-defined]
            except (TypeError, ValueError):
                return f"{label}: {h.value!r} is not a number"  # type: ignore[attr-defined]
            if not lo <= v <= hi:
                return f"{label} must be in {lo:g}..{hi:g} (got {v:g})"
        return None

    def params_changed(self) -> None:
        """A parameter widget changed: re-run with the new config. A value outside its range or
        refused by the config is a message, and the widgets go back to the config in use."""
        bad = self.out_of_range()
        if bad is not None:
            self.s.notify("Invalid parameter", bad, color="yellow")
            self._show_config(self.s.cfg)
            return
        try:
            cfg = self.config_from_widgets()
        except ValueError as err:  # __post_init__ refused a value
            self.s.notify("Invalid parameter", str(err), color="yellow")
            self._show_config(self.s.cfg)
            return
        self.s.cfg = cfg
        self.s.request_update("params")

    def set_config(self, cfg: PipelineConfig) -> None:
        """Set every parameter widget from ``cfg`` and re-run."""
        self.s.cfg = cfg
        self._show_config(cfg)
        self.s.request_update("params")

    def _show_config(self, cfg: PipelineConfig) -> None:
        s = self.s
        with s.quiet():
            self.k_slider.value = cfg.normals.k  # type: ignore[misc]  # viser's value setter: mypy sees it read-only
            self.p_slider.value = cfg.features.p  # type: ignore[misc]  # viser's value setter: mypy sees it read-only
            self.voxel_num.value = cfg.crop.voxel_size_mm  # type: ignore[misc]  # viser's value setter: mypy sees it read-only
            self.reg_method_dd.value = cfg.registration.method  # type: ignore[misc]  # viser's value setter: mypy sees it read-only
            self.scan_voxel_num.value = cfg.registration.scan_voxel_mm  # type: ignore[misc]  # viser's value setter: mypy sees it read-only
            self.radius_num.value = cfg.centerline.rod_radius_mm or s.ws.template.rod_radius_mm  # type: ignore[misc]  # viser's value setter: mypy sees it read-only
            self.icp_dist_num.value = cfg.registration.max_correspondence_mm  # type: ignore[misc]  # viser's value setter: mypy sees it read-only
            self.icp_iter_num.value = cfg.registration.max_iterations  # type: ignore[misc]  # viser's value setter: mypy sees it read-only
            self.msac_num.value = cfg.plane.threshold_mm  # type: ignore[misc]  # viser's value setter: mypy sees it read-only

    def reset_config(self) -> None:
        """Back to the workspace's config."""
        self.set_config(self.s.ws.cfg)

    def apply_config(self) -> None:
        """Make this browser's config the workspace config (every browser follows)."""
        s = self.s
        if s.cfg_hash == s.ws.config_hash:
            s.notify("Workspace config", "This already is the workspace config.", auto_close=3)
            return
        s.ws.set_config(s.cfg)
        s.emit(EventKind.CONFIG)
        s.notify(
            "Workspace config changed",
            f"config {s.cfg_hash}: features are recomputed on demand; retrain for suggestions under it.",
            color="orange",
            auto_close=10,
        )

    # -- what the last run says --------------------------------------------------------------
    def show_running(self) -> None:
        """A run was requested."""
        self.status_md.content = "… running"

    def show_error(self, msg: str) -> None:
        """The run failed with ``msg``."""
        self.status_md.content = f"✗ **Pipeline error:** {msg}"

    def show_result(self, res: PipelineResult, timing: dict[str, float], arch_gap_mm: float | None) -> None:
        """Status line, diagnostics and stage details of a finished run."""
        self.diag_md.content = panels.diagnostics_markdown(res)
        self.show_stage()
        self.status_md.content = (
            f"{'✓' if res.ok else '✗'} updated in **{timing['total_ms']:.0f} ms** "
            f"(pipeline {timing['pipeline_ms']:.0f}, "
            f"draw {timing['draw_ms']:.0f}; reused: {', '.join(res.reused) or 'none'})"
            + (f" · arch gap **{arch_gap_mm:.3f} mm**" if arch_gap_mm is not None else "")
        )

    def show_stage(self) -> None:
        """The details table of the chosen stage."""
        self.stage_md.content = panels.stage_details_markdown(self.s.result, self.stage_dd.value)

    def draw_profile(self, res: PipelineResult) -> None:
        """The sorted distance profile (the features) as a plot."""
        f = res.features
        if f is None or len(f.features) < 2:
            self.profile_plot.data = (np.array([0.0, 1.0]), np.zeros(2))
            return
        x = np.arange(len(f.features), dtype=np.float64)
        self.profile_plot.data = (x, f.features.astype(np.float64))


__all__ = ["PARAM_RANGES", "PipelineTab"]
