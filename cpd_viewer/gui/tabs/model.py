"""The Model tab: the feature set, Retrain (progress, live loss curve), the parity plot, the arch-gap
calibration plot, and the registered model versions."""

from __future__ import annotations

import logging
import threading
from typing import TYPE_CHECKING, Any

import numpy as np
import viser
import viser.uplot as vup

from cpd_viewer.errors import CpdError
from cpd_viewer.gui import panels
from cpd_viewer.gui.events import EventKind
from cpd_viewer.store import ANGLES_DEG
from cpd_viewer.workspace import FEATURE_SET_INFO

if TYPE_CHECKING:
    from cpd_viewer.gui.session import Session
    from cpd_viewer.gui.training import TrainingState

log = logging.getLogger(__name__)


def _version(option: str) -> int | None:
    """The model version of a dropdown option (``"v3 (gap-plus, ...)"`` -> 3)."""
    if not option.startswith("v"):
        return None
    return int(option[1:].split(" ", 1)[0])


class ModelTab:
    """Model widgets. State: the plotly handles (created on first use) and the calibration job."""

    def __init__(self, session: Session) -> None:
        self.s = session
        ws = session.ws
        g = session.gui
        u = session.user
        self.features_dd = g.add_dropdown(
            "Feature set",
            tuple(FEATURE_SET_INFO),
            initial_value=ws.model_features,
            hint="what the model is trained on and predicts from (shared by every browser)",
        )
        self.features_md = g.add_markdown(panels.feature_set_markdown(ws.model_features))
        self.model_md = g.add_markdown(panels.model_markdown(None))
        self.retrain_btn = g.add_button("Retrain", color="green", icon=viser.Icon.PLAYER_PLAY)
        self.train_md = g.add_markdown("")
        self.train_bar = g.add_progress_bar(0.0, animated=False)
        self.loss_plot = g.add_uplot(
            data=(np.array([0.0, 1.0]), np.zeros(2), np.zeros(2)),
            series=(
                vup.Series(label="epoch"),
                vup.Series(label="train RMSE °", stroke="#1f77b4", width=2),
                vup.Series(label="val RMSE °", stroke="#d62728", width=2),
            ),
            scales={"x": vup.Scale(time=False), "y": vup.Scale(auto=True)},
            title="Training loss (RMSE, degrees)",
            aspect=1.6,
            visible=False,
        )
        self.parity: Any = None  # plotly, created on the first result (plotly.js is ~3 MB)
        self.parity_slot = g.add_folder("Parity plot (cross-validated)", expand_by_default=True)
        with self.parity_slot:
            self.parity_md = g.add_markdown("_Retrain, or pick a model version below and show its parity plot._")
        self.gap_plot: Any = None  # plotly, created on demand
        self._gap_job: threading.Thread | None = None
        self.gap_slot = g.add_folder("Arch gap vs label (calibration)", expand_by_default=False)
        with self.gap_slot:
            self.gap_md = g.add_markdown("_The gap-plus input of every labelled scan against its label, per fastener._")
            self.gap_btn = g.add_button("Show arch gap vs label", icon=viser.Icon.CHART_DOTS, color="gray")
        with g.add_folder("Learning curve", expand_by_default=False):
            self.learning_md = g.add_markdown("_Retrain to see how the error falls with labelled fasteners._")
            self.learning_plot = g.add_uplot(
                data=(np.array([1.0, 2.0]), np.zeros(2)),
                series=(
                    vup.Series(label="labelled fasteners"),
                    vup.Series(label="held-out RMSE (states)", stroke="#2ca02c", width=2),
                ),
                scales={"x": vup.Scale(time=False), "y": vup.Scale(auto=True)},
                title="Held-out error vs labelled fasteners",
                aspect=1.6,
                visible=False,
            )
        self.model_dd = g.add_dropdown("Model version", ("(none)",), initial_value="(none)")
        self.use_model_btn = g.add_button("Use this model for suggestions", icon=viser.Icon.CHECK)
        self.parity_btn = g.add_button("Show its parity plot", icon=viser.Icon.CHART_DOTS, color="gray")
        self.features_dd.on_update(lambda e: u(self.set_feature_set, self.features_dd.value))
        self.gap_btn.on_click(lambda e: self.show_gap_calibration())
        self.retrain_btn.on_click(lambda e: self.retrain())
        self.parity_btn.on_click(lambda e: self.show_parity(self.model_dd.value))
        self.use_model_btn.on_click(lambda e: self.use_model(self.model_dd.value))

    # -- training ----------------------------------------------------------------------------
    def retrain(self) -> None:
        """Start a retrain (one at a time for the whole app)."""
        if not self.s.context.training.start(self.s.client):
            self.s.notify("Training running", "One retrain at a time: wait for it to finish.", auto_close=3)

    def show_training(self, st: TrainingState) -> None:
        """Button, progress bar, message and loss curve of the training job; the parity plot at its end."""
        running = st.running
        self.retrain_btn.disabled = running
        self.retrain_btn.label = "Training…" if running else "Retrain"
        self.train_bar.value = 100.0 * st.fraction  # type: ignore[misc]  # viser's value setter: mypy sees it read-only
        self.train_bar.animated = running
        self.train_md.content = (f"**{st.message}**" if st.message else "") + (
            f" — {st.curve_label}" if running and st.curve_label else ""
        )
        if len(st.epochs) >= 2:
            self.loss_plot.visible = True
            self.loss_plot.data = (np.asarray(st.epochs), np.asarray(st.train_rmse), np.asarray(st.val_rmse))
        if not running and st.result is not None:
            r = st.result
            self._show_parity(r.version, r.metrics, r.y_true, r.y_cv, r.scan_ids, r.groups)

    # -- plots ---------------------------------------------------------------------------------
    def show_parity(self, option: str) -> None:
        """The parity plot of a registered model (from the CV predictions stored with it)."""
        version = _version(option)
        if version is None:
            return
        rec = self.s.ws.store.get_model(version)
        cvp = (rec.metrics or {}).get("cv_predictions") if rec is not None else None
        if rec is None or not cvp:
            self.parity_md.content = "_No cross-validated predictions stored with this model._"
            return
        y_cv = np.array([np.nan if v is None else v for v in cvp["y_cv"]], float)
        self._show_parity(
            rec.version,
            rec.metrics,
            np.asarray(cvp["y_true"], float),
            y_cv,
            np.asarray(cvp["scan_id"]),
            np.asarray(cvp["group"]),
        )

    def _show_parity(
        self,
        version: int,
        metrics: dict,
        y_true: np.ndarray,
        y_cv: np.ndarray,
        scan_ids: np.ndarray,
        groups: np.ndarray,
    ) -> None:
        import plotly.graph_objects as go

        ok = np.isfinite(y_cv)
        if not ok.any():
            self.parity_md.content = "_No cross-validated predictions (labels from at least 2 fasteners needed)._"
            return
        jitter = (np.random.default_rng(0).random(int(ok.sum())) - 0.5) * 8.0
        fig = go.Figure()
        fig.add_trace(
            go.Scatter(x=[-20, 290], y=[-20, 290], mode="lines", line=dict(color="#888", dash="dash"), name="ideal")
        )
        fig.add_trace(
            go.Scatter(
                x=[-20, 290],
                y=[2.5, 312.5],
                mode="lines",
                line=dict(color="#ccc", width=1),
                name="±22.5°",
                showlegend=True,
            )
        )
        fig.add_trace(
            go.Scatter(x=[-20, 290], y=[-42.5, 267.5], mode="lines", line=dict(color="#ccc", width=1), showlegend=False)
        )
        fig.add_trace(
            go.Scatter(
                x=y_true[ok] + jitter,
                y=y_cv[ok],
                mode="markers",
                name="CV prediction",
                marker=dict(size=6, color="#1f77b4", opacity=0.75),
                text=[f"scan #{i} (fastener {g})" for i, g in zip(scan_ids[ok], groups[ok], strict=True)],
            )
        )
        cv = metrics.get("cv") or {}
        fig.update_layout(
            title=dict(
                text=f"v{version}: CV RMSE {cv.get('rmse_deg', float('nan')):.1f}° "
                f"({cv.get('rmse_states', float('nan')):.2f} states, {cv.get('rmse_mm', float('nan')):.3f} mm)",
                font=dict(size=12),
            ),
            xaxis=dict(title="label (°)", range=[-30, 300], tickvals=list(ANGLES_DEG)),
            yaxis=dict(title="predicted (°)", range=[-30, 300], tickvals=list(ANGLES_DEG)),
            margin=dict(l=50, r=10, t=40, b=40),
            height=320,
            legend=dict(orientation="h", y=-0.25),
        )
        self.parity_md.content = ""
        self.parity = self._put_plot(self.parity, self.parity_slot, fig)

    def _put_plot(self, handle: Any, slot: Any, fig: Any) -> Any:
        """Show ``fig`` in ``handle`` (a plotly handle), creating it in ``slot`` the first time
        (plotly.js is ~3 MB: sent only when a plot is first wanted)."""
        if handle is None:
            with slot:
                return self.s.gui.add_plotly(fig, aspect=1.0, config={"displayModeBar": False})
        handle.figure = fig
        return handle

    def show_gap_calibration(self, _from_worker: bool = False) -> None:
        """Scatter of the cached arch gap (gap-plus) of every labelled scan against its label, a line
        per fastener: how well the measurement separates the states across fasteners."""
        import plotly.graph_objects as go

        ws = self.s.ws
        labelled = ws.store.scan_ids("labelled")
        y, gap, ids = ws.labelled_feature_values("gap-plus")
        missing = len(labelled) - len(y)
        if missing > 0 and ws.model_features == "gap-plus" and not _from_worker:
            if self._gap_job is not None and self._gap_job.is_alive():
                return
            self.gap_md.content = f"_Measuring the arch gap of {missing} labelled scans…_"

            def job() -> None:
                try:
                    ws.compute_features(
                        labelled,
                        progress=lambda d, n: setattr(
                            self.gap_md, "content", f"_Measuring the arch gap: {d} / {n} scans…_"
                        ),
                    )
                except CpdError as err:
                    self.s.notify("Arch gap", f"could not measure: {err}", color="red")
                    return
                self.show_gap_calibration(_from_worker=True)

            self._gap_job = threading.Thread(target=job, name="cpd-gap-calibration", daemon=True)
            self._gap_job.start()
            return
        if not len(y):
            self.gap_md.content = (
                "_No arch-gap values for labelled scans: label scans, or switch the feature set to "
                "gap-plus to measure them._"
            )
            return
        fastener_of = {r.scan.id: r.scan.fastener_id or "?" for r in ws.store.list_scans("labelled")}  # one query
        fasteners = np.array([fastener_of.get(int(i), "?") for i in ids])
        fig = go.Figure()
        for f in sorted(set(fasteners)):
            m = fasteners == f
            order = np.argsort(y[m], kind="stable")
            fig.add_trace(
                go.Scatter(
                    x=y[m][order],
                    y=gap[m][order],
                    mode="markers+lines",
                    name=f"fastener {f}",
                    line=dict(width=1),
                    marker=dict(size=6),
                    text=[f"scan #{i}" for i in ids[m][order]],
                )
            )
        fig.update_layout(
            title=dict(
                text=f"arch gap of {len(y)} labelled scans, {len(set(fasteners))} fasteners", font=dict(size=12)
            ),
            xaxis=dict(title="label (°)", range=[-30, 300], tickvals=list(ANGLES_DEG)),
            yaxis=dict(title="arch gap (mm)"),
            margin=dict(l=50, r=10, t=40, b=40),
            height=320,
            showlegend=len(set(fasteners)) <= 12,
        )
        self.gap_md.content = ""
        self.gap_plot = self._put_plot(self.gap_plot, self.gap_slot, fig)

    # -- model versions ------------------------------------------------------------------------
    def refresh_models(self) -> None:
        """The feature set, the model list and the active model's summary."""
        s = self.s
        recs = s.ws.store.list_models()
        active = s.ws.active_model()
        fs = s.ws.model_features
        opts = tuple(panels.model_option(r, s.ws.model_feature_set(r)) for r in reversed(recs)) or ("(none)",)
        with s.quiet():
            if self.features_dd.value != fs:
                self.features_dd.value = fs  # type: ignore[misc]  # viser's value setter: mypy sees it read-only
            self.model_dd.options = opts
            if active is not None:
                self.model_dd.value = panels.model_option(active, fs)  # type: ignore[misc]  # viser's value setter: mypy sees it read-only
        self.features_md.content = panels.feature_set_markdown(fs)
        self.model_md.content = (
            panels.model_markdown(active) if active is not None else panels.no_model_markdown(fs, len(recs))
        )
        self.show_learning(None if active is None else (active.metrics or {}).get("learning_curve"))

    def show_learning(self, curve: dict | None) -> None:
        """The active model's learning curve (recorded at its retrain) and the fasteners still needed."""
        from cpd_viewer.workspace.learning import more_fasteners_text

        self.learning_md.content = panels.learning_markdown(curve, more_fasteners_text(curve, 0.2))
        pts = (curve or {}).get("points") or {}
        if len(pts) >= 2:
            ns = sorted(int(n) for n in pts)
            self.learning_plot.data = (np.asarray(ns, float), np.asarray([pts[str(n)]["rmse_states_mean"] for n in ns]))
            self.learning_plot.visible = True
        else:
            self.learning_plot.visible = False

    def set_feature_set(self, name: str) -> None:
        """Switch the workspace model's feature set (every browser follows)."""
        s = self.s
        if name == s.ws.model_features:
            return
        try:
            rec = s.ws.set_model_features(name)
        except CpdError as err:
            s.notify("Cannot switch the feature set", str(err), color="red")
            return
        if rec is not None and not s.ws.store.get_predictions(rec.version):
            try:
                s.ws.predict_all(rec.version)
            except CpdError as err:
                log.warning("predictions of v%s failed: %s", rec.version, err)
        s.emit(EventKind.MODEL)
        s.notify(
            "Feature set",
            f"Model inputs now {name!r}: "
            + (f"suggestions from model v{rec.version}" if rec is not None else "retrain to get suggestions"),
            auto_close=4,
        )

    def use_model(self, option: str) -> None:
        """Make a registered model version the one suggestions come from (every browser follows)."""
        s = self.s
        version = _version(option)
        if version is None:
            return
        try:
            model = s.ws.load_model(version)
        except CpdError as err:
            s.notify("Cannot use that model", str(err), color="red")
            return
        if model is None:
            s.notify("Cannot use that model", f"v{version} has no file", color="red")
            return
        s.ws.store.set_active_model(version)
        if not s.ws.store.get_predictions(version):
            s.ws.predict_all(version)
        s.emit(EventKind.MODEL)
        s.notify("Model", f"Suggestions now from model v{version}", auto_close=3)


__all__ = ["ModelTab"]
