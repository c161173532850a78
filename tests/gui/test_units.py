"""The app's pure parts: the latest-request-wins worker, picking, panel text, drawers on a scene."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from cpd_viewer.gui import panels
from cpd_viewer.gui.draw import LAYERS, DrawContext, colormap, decimate, draw
from cpd_viewer.gui.picking import distance_mm, nearest_to_ray, point_to_plane_mm, ray_to_frame
from cpd_viewer.gui.worker import LatestWorker

from .fastener import make_scan, make_template


def test_worker_runs_latest_and_drops_superseded():
    w = LatestWorker("t")
    gate = threading.Event()
    ran: list[int] = []

    def job(ticket, n):
        if n == 0:
            gate.wait(5)
        ran.append(n)

    w.submit(job, 0)
    time.sleep(0.05)
    for n in range(1, 20):  # all pending while job 0 blocks: only the last survives
        w.submit(job, n)
    gate.set()
    assert w.wait_idle(5)
    assert ran == [0, 19]
    assert w.dropped == 18
    w.close()


def test_worker_ticket_goes_stale_and_errors_do_not_kill_it():
    errors = []
    w = LatestWorker("t", on_error=errors.append)
    seen = {}
    started = threading.Event()

    def slow(ticket):
        started.set()
        time.sleep(0.2)
        seen["stale"] = ticket.stale

    def boom(ticket):
        raise RuntimeError("boom")

    w.submit(slow)
    started.wait(2)
    w.submit(boom)
    assert w.wait_idle(5)
    assert seen["stale"] is True and len(errors) == 1 and str(errors[0]) == "boom"
    ok = []
    w.submit(lambda t: ok.append(1))
    assert w.wait_idle(5) and ok == [1]
    w.close()
    with pytest.raises(RuntimeError):
        w.submit(lambda t: None)


def test_nearest_to_ray_prefers_the_front_surface():
    pts = np.array([[0.0, 0, 100], [0.2, 0, 200], [5.0, 5, 150], [0, 0, -50]])
    i, d = nearest_to_ray(pts, np.zeros(3), [0, 0, 1])
    assert i == 0 and d == pytest.approx(0.0)
    assert nearest_to_ray(pts, np.zeros(3), [1, 0, 0], max_distance_mm=1.0) is None
    assert nearest_to_ray(np.zeros((0, 3)), np.zeros(3), [0, 0, 1]) is None


def test_ray_to_frame_and_measures():
    T = np.eye(4)
    T[:3, :3] = [[1, 0, 0], [0, -1, 0], [0, 0, -1]]
    T[:3, 3] = [0, 0, 600]
    o, d = ray_to_frame(T, [0, 0, 600], [0, 0, -2])
    assert np.allclose(o, 0) and np.allclose(d, [0, 0, 1])
    assert distance_mm([0, 0, 0], [3, 4, 0]) == pytest.approx(5.0)
    assert point_to_plane_mm([0, 0, 2], [0, 0, 1], -1.0) == pytest.approx(1.0)


def test_decimate_and_colormap():
    assert decimate(10, 100, False) == slice(None)
    idx = decimate(1000, 100, False)
    assert len(idx) == 100 and idx[0] == 0 and idx[-1] == 999
    assert decimate(1000, 100, True) == slice(None)
    c = colormap(np.linspace(0, 1, 11))
    assert c.dtype == np.uint8 and c.shape == (11, 3) and not np.array_equal(c[0], c[-1])


def test_panels_text():
    from cpd_viewer.pipeline import run_pipeline

    tpl = make_template()
    res = run_pipeline(make_scan(90, seed=3, step=1.3), tpl)
    md = panels.diagnostics_markdown(res)
    for stage in ("preprocess", "registration", "crop", "normals", "centerline", "plane", "features"):
        assert f"| {stage} |" in md
    assert "pass" in md and "fitness" in md
    assert panels.diagnostics_markdown(None) == "_No pipeline run yet._"
    html = panels.legend_html({layer.key: True for layer in LAYERS}, {"rod": (10, 20)})
    assert "10 of 20" in html and all(layer.label in html for layer in LAYERS)
    assert "hidden" in panels.suggestion_markdown(90.0, 5.0, 1, hidden=True)
    assert "90°" in panels.suggestion_markdown(90.0, 5.0, 1, hidden=False)
    assert "No model" in panels.suggestion_markdown(None, None, None, hidden=False)
    flagged = panels.suggestion_markdown(90.0, 5.0, 1, hidden=False, flags=("novel: unlike every training scan <x>",))
    assert "Check by eye" in flagged and "novel: unlike" in flagged and "<x>" not in flagged  # escaped
    assert "Check by eye" not in panels.suggestion_markdown(90.0, 5.0, 1, hidden=False)
    assert panels.fmt(0.123456) == "0.123" and panels.fmt(12345) == "12,345" and panels.fmt(float("inf")) == "n/a"


class _RecordingScene:
    """A stand-in SceneApi that records what the drawers add."""

    def __init__(self):
        self.nodes: dict[str, tuple[str, dict]] = {}

    def __getattr__(self, name):
        if name.startswith("add_"):

            def add(node, *args, **kw):
                self.nodes[node] = (name, {"args": args, **kw})

            return add
        raise AttributeError(name)

    def remove_by_name(self, node):
        for n in [n for n in self.nodes if n == node or n.startswith(node + "/")]:
            del self.nodes[n]


def test_drawers_send_centred_float16_and_reuse_unchanged_stages():
    from dataclasses import replace

    from cpd_viewer.pipeline import run_pipeline

    tpl = make_template()
    scan = make_scan(180, seed=4, step=1.3)
    res = run_pipeline(scan, tpl)
    sc = _RecordingScene()
    ctx = DrawContext(sc, budget=10_000)  # type: ignore[arg-type]
    draw(res, ctx)
    kind, kw = sc.nodes["/scan/rod/points"]
    assert kind == "add_point_cloud" and kw["precision"] == "float16" and kw["args"][0].dtype == np.float16
    # Sent relative to the node's position: within float16's step (< 0.06 mm this close) of the exact points,
    # which the server keeps for picking.
    sent = kw["args"][0].astype(np.float64) + np.asarray(kw["position"])
    half_step = float(np.spacing(np.float16(np.abs(kw["args"][0]).max()))) / 2
    assert half_step <= 0.0625 and np.abs(sent - res.crop.rod_points).max() <= half_step + 1e-9
    assert np.array_equal(ctx.shown["rod"][0], res.crop.rod_points)
    assert sc.nodes["/scan/boxes/pose"][0] == "add_frame"
    kind, kw = sc.nodes["/scan/boxes/pose/removal"]
    assert kind == "add_line_segments" and kw["args"][0].shape == (12 * len(res.crop.boxes), 2, 3)
    assert sc.nodes["/scan/plane/disk"][0] == "add_box"
    assert sc.nodes["/scan/projections/lines"][1]["args"][0].shape[1:] == (2, 3)
    assert ctx.counts["normals"][0] <= ctx.normals_budget
    # A p change: only the features drawer runs again.
    sc.nodes.clear()
    res2 = run_pipeline(scan, tpl, replace(res.config, features=replace(res.config.features, p=300)), previous=res)
    draw(res2, ctx)
    assert set(sc.nodes) == {"/scan/projections/lines"}
    with pytest.raises(TypeError):
        draw(object(), ctx)


def test_worker_settle_runs_a_burst_once_with_its_last_value():
    import time as _time

    ran: list[int] = []
    w = LatestWorker("test-settle")
    for v in range(10):
        w.submit(lambda t, v: ran.append(v), v, settle_s=0.05)
        _time.sleep(0.01)  # closer together than the settle time
    assert w.wait_idle(5)
    assert ran == [9]
    w.submit(lambda t, v: ran.append(v), 10)  # no settle: at once
    assert w.wait_idle(5) and ran == [9, 10]
    w.close()


def test_model_panel_states_the_error_bound():
    from cpd_viewer.store import ModelRecord

    def rec(bound):
        m = {"cv": {"rmse_deg": 9.0, "rmse_states": 0.2, "rmse_mm": 0.07, "within_half_state": 0.9}, "cv_folds": 5}
        if bound is not None:
            m["error_bound_deg"] = bound
        return ModelRecord(
            version=3, created_at="2026-12-17T10:00:00Z", config_hash="h", trainer="lm", n_labels=70,
            metrics=m, path="m.pt", training_set_id=None, note=None,
        )  # fmt: skip

    ok = panels.model_markdown(rec(40.5))
    assert "worst error on an unseen fastener (bound), states | 0.900 |" in ok and "Unbounded" not in ok
    bad = panels.model_markdown(rec(121.5))
    assert "| 2.700 |" in bad and "**Unbounded**" in bad
    assert "bound" not in panels.model_markdown(rec(None))
