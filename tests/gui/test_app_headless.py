"""Every callback of the app, driven server-side (no browser): a real ViserServer on port 0, one
server-wide session, ``handle.value = ...`` fires the callback with ``event.client is None``."""

from __future__ import annotations

import time

import numpy as np
import pytest

from cpd_viewer.config import config_hash
from cpd_viewer.gui.draw import LAYERS
from cpd_viewer.store import ScanFilter


def synthetic_scan(angle: float = 90, seed: int = 777):
    """(N, 3) points of a small synthetic WJ-8 scan (scan frame, mm)."""
    from cpd_viewer.synth import ScannerConfig, make_fastener, scan_fastener
    from cpd_viewer.synth.scanner import fastener_rng

    f = make_fastener(fastener_rng(seed, 0), fastener_id=0)
    return scan_fastener(f, angle, "tighten", np.random.default_rng(seed), ScannerConfig(scale=0.2)).scan.points


def wait(s, timeout=60):
    assert s.wait_idle(timeout), "worker did not finish"


def test_session_loads_first_scan_and_draws_layers(app):
    s = app.shared
    assert s.scan_id is not None and s.result is not None and s.result.ok
    for key in ("raw", "template", "rod", "centerline"):
        assert key in s.ctx.shown, key
    # Nodes exist in the server scene (float32 clouds under the layer frames).
    names = set(app.server.scene._handle_from_node_name)
    assert "/scan/rod/points" in names and "/scan/boxes/pose" in names and "/scan/plane/disk" in names
    assert "/scan/projections/lines" in names
    assert "updated in" in s.pipeline.status_md.content
    assert "registration" in s.pipeline.diag_md.content and "pass" in s.pipeline.diag_md.content
    assert "labelled" in s.browser.counts_md.content
    s.pipeline.stage_dd.value = "plane"
    assert "inliers" in s.pipeline.stage_md.content and "plane" in s.pipeline.stage_md.content


def test_k_change_reruns_from_normals_only(app):
    s = app.shared
    s.pipeline.k_slider.value = 24
    wait(s)
    r = s.result
    assert r.config.normals.k == 24
    assert set(r.reused) >= {"preprocess", "registration", "crop", "plane"}
    assert "normals" not in r.reused
    assert s.last_timing["pipeline_ms"] < 5000
    assert "k=24" in s.pipeline.diag_md.content


def test_p_change_reruns_features_only(app):
    s = app.shared
    s.pipeline.p_slider.value = 400
    wait(s)
    r = s.result
    assert len(r.features.features) == 400
    assert set(r.reused) == {"preprocess", "registration", "crop", "normals", "centerline", "plane"}
    # The distance profile plot follows p.
    assert len(s.pipeline.profile_plot.data[0]) == 400


@pytest.mark.parametrize(
    "attr, value, check",
    [
        ("msac_num", 0.3, lambda c: c.plane.threshold_mm == 0.3),
        ("voxel_num", 0.8, lambda c: c.crop.voxel_size_mm == 0.8),
        ("radius_num", 7.0, lambda c: c.centerline.rod_radius_mm == 7.0),
        ("icp_dist_num", 3.0, lambda c: c.registration.max_correspondence_mm == 3.0),
        ("icp_iter_num", 20, lambda c: c.registration.max_iterations == 20),
        ("scan_voxel_num", 2.0, lambda c: c.registration.scan_voxel_mm == 2.0),
    ],
)
def test_advanced_parameters(app, attr, value, check):
    s = app.shared
    getattr(s.pipeline, attr).value = value
    wait(s)
    assert check(s.result.config)
    assert s.result.features is not None


def test_registration_method_dropdown_reruns_registration(app):
    s = app.shared
    assert s.pipeline.reg_method_dd.value == "features" and s.result.registration.method == "features"
    s.pipeline.reg_method_dd.value = "icp"
    wait(s)
    r = s.result
    assert r.config.registration.method == "icp" and r.registration.method == "icp"
    assert "registration" not in r.reused and "preprocess" in r.reused
    assert r.registration.ok or r.failed_stage == "registration"  # a clear failed stage, never a crash
    s.pipeline.reset_cfg_btn.value = True
    wait(s)
    assert s.pipeline.reg_method_dd.value == "features" and s.result.registration.method == "features"


def test_arch_gap_layer_shows_the_gap_plus_measurement(app):
    s, ws = app.shared, app.ws
    assert not s.layers.layer_visible["gap"] and s.arch_gap_mm is None  # off by default: costs a measurement
    s.set_layer("gap", True)
    wait(s)
    names = set(app.server.scene._handle_from_node_name)
    assert "/scan/gap/lines" in names and "/scan/gap/label" in names
    # The drawn number is the model's gap-plus input of this scan (known answer: the cache).
    cached = ws.features_of(s.scan_id)
    assert cached is not None and s.arch_gap_mm == pytest.approx(float(cached[0]), abs=1e-6)
    assert "arch gap" in s.pipeline.status_md.content
    s.pipeline.p_slider.value = 300  # a re-run reuses the measurement's inputs; the layer stays
    wait(s)
    assert "/scan/gap/lines" in set(app.server.scene._handle_from_node_name)
    s.set_layer("gap", False)
    s.pipeline.p_slider.value = 400
    wait(s)
    assert "/scan/gap/lines" not in set(app.server.scene._handle_from_node_name)


def test_invalid_parameter_is_a_notification(app):
    s = app.shared
    before = s.cfg
    s.pipeline.k_slider.value = 2  # viser does not clamp; NormalsConfig refuses k < 3
    assert s.cfg == before
    assert any(t == "Invalid parameter" for t, _, _ in app.notifications)


def test_reset_and_apply_config(app):
    s = app.shared
    s.pipeline.k_slider.value = 20
    wait(s)
    s.pipeline.reset_cfg_btn.value = True
    wait(s)
    assert s.cfg == app.ws.cfg and s.pipeline.k_slider.value == app.ws.cfg.normals.k
    s.pipeline.k_slider.value = 18
    wait(s)
    s.pipeline.apply_cfg_btn.value = True
    assert app.ws.cfg.normals.k == 18
    assert app.ws.store.get_config(config_hash(app.ws.cfg)) is not None


def test_layer_toggles_and_legend(app):
    s = app.shared
    for layer in LAYERS:
        cb = s.layers.layer_cbs[layer.key]
        cb.value = not layer.visible
        assert s.layer_nodes[layer.key].visible == (not layer.visible)
        assert s.layers.layer_visible[layer.key] == (not layer.visible)
    assert "Rod points" in s.layers.legend_html.content and "opacity:0.4" in s.layers.legend_html.content


def test_display_budget_exact_and_colour(app):
    s = app.shared
    n = s.scan.n_points
    s.layers.budget_num.value = 5000
    wait(s)
    assert s.ctx.counts["raw"] == (5000, n)
    nc = len(s.result.centerline.points)
    assert s.ctx.counts["centerline"] == (min(nc, s.ctx.centerline_budget), nc)
    s.layers.budget_num.value = 1000  # the display budget caps the centerline too
    wait(s)
    assert s.ctx.counts["centerline"] == (min(nc, 1000), nc)
    s.layers.exact_cb.value = True
    wait(s)
    assert s.ctx.counts["raw"] == (n, n) and s.ctx.counts["centerline"] == (nc, nc)
    s.layers.color_dd.value = "Rod by surface variation"
    wait(s)
    s.layers.color_dd.value = "Centerline by plane distance"
    wait(s)
    s.layers.size_sl.value = 1.0
    wait(s)
    assert s.ctx.point_size_mm == 1.0


def test_filters_state_and_navigation(app):
    s, store = app.shared, app.ws.store
    s.browser.filter_dd.value = "Unlabelled"
    assert s.browser.filter_ids and all(store.current_label(i) is None for i in s.browser.filter_ids)
    s.browser.filter_dd.value = "Labelled"
    s.browser.state_dd.value = "90°"
    assert s.browser.filter_ids and all(store.current_label(i).angle_deg == 90 for i in s.browser.filter_ids)
    s.browser.state_dd.value = "any state"
    s.browser.filter_dd.value = "All scans"
    first = s.browser.filter_ids[0]
    s.go_to(first)
    s.browser.nav.value = "Next ▶"
    assert s.scan_id == s.browser.filter_ids[1]
    s.browser.nav.value = "◀ Previous"
    assert s.scan_id == first
    s.browser.nav.value = "◀ Previous"  # start of list: wraps to its end, with a notice
    assert s.scan_id == s.browser.filter_ids[-1] and any(t == "From the end" for t, _, _ in app.notifications)
    s.browser.nav.value = "Next ▶"  # and back
    assert s.scan_id == first and any(t == "From the start" for t, _, _ in app.notifications)
    s.browser.nav.value = "Most useful"
    assert store.current_label(s.scan_id) is None
    for f in (
        "Most uncertain first",
        "Model and label disagree",
        "A stage failed",
        "Flagged (unsure / bad)",
        "Next most useful (queue)",
    ):
        s.browser.filter_dd.value = f  # every filter queries without error
    s.browser.filter_dd.value = "All scans"
    # The scan dropdown jumps.
    title = next(t for t, i in s.browser.option_ids.items() if i == s.browser.filter_ids[3])
    s.browser.scan_dd.value = title
    assert s.scan_id == s.browser.filter_ids[3]
    wait(s)


def test_state_filter_on_unlabelled_scans_is_the_models_suggestion(app):
    """Found by a hotkey drive: 'Unlabelled' + a state listed labelled scans (the state was the
    label's), so auto-advance wrapped back to scans already labelled."""
    from cpd_viewer.store import nearest_state_deg

    s, store = app.shared, app.ws.store
    s.browser.filter_dd.value = "Unlabelled"
    unlabelled = set(s.browser.filter_ids)
    assert unlabelled
    seen: set[int] = set()
    for st in ("0°", "45°", "90°", "135°", "180°", "225°", "270°"):
        s.browser.state_dd.value = st
        ids = s.browser.filter_ids
        assert set(ids) <= unlabelled, st
        for i in ids:
            assert nearest_state_deg(s.row_of(i).prediction.angle_deg) == int(st.rstrip("°"))
        seen |= set(ids)
        if ids:
            assert f"Unlabelled · model suggests {st}" in s.browser.counts_md.content
    assert seen == {i for i in unlabelled if s.row_of(i).prediction is not None} and seen
    # Auto-advance after labelling inside such a filter never lands on a labelled scan.
    st = next(f"{a}°" for a in (0, 45, 90, 135, 180, 225, 270)
              if len(store.scan_ids(ScanFilter.preset("unlabelled", predicted_state_deg=a))) >= 2)  # fmt: skip
    s.browser.state_dd.value = st
    first, second = s.browser.filter_ids[:2]
    s.go_to(first)
    s.label(int(st.rstrip("°")))
    assert s.scan_id == second and store.current_label(second) is None
    assert first not in s.browser.filter_ids
    assert not any(t == "Filter done" for t, _, _ in app.notifications)
    while len(s.browser.filter_ids) > 1:  # to the filter's last scan, and past it
        s.label(int(st.rstrip("°")))
    last = s.scan_id
    s.label(int(st.rstrip("°")))
    assert s.scan_id != last and store.current_label(s.scan_id) is None and not s.browser.filter_ids
    assert any(t == "Filter done" and f"#{s.scan_id} is the next unlabelled" in b for t, b, _ in app.notifications)
    s.browser.filter_dd.value = "Labelled"  # there the state is the label's
    assert s.browser.filter_ids and all(
        store.current_label(i).angle_deg == int(st.rstrip("°")) for i in s.browser.filter_ids
    )
    assert f"Labelled · labelled {st}" in s.browser.counts_md.content
    s.browser.state_dd.value = "any state"
    s.browser.filter_dd.value = "All scans"


def test_a_label_says_so_in_the_panel_and_only_a_relabel_raises_a_toast(app):
    s = app.shared
    s.labelling.auto_cb.value = False
    sid = next(iter(app.ws.store.scan_ids("unlabelled")))
    s.go_to(sid)
    n0 = len(app.notifications)
    s.label(90)
    assert f"#{sid}: 90°" in s.labelling.last_md.content and "undoes" in s.labelling.last_md.content
    assert not any(t in ("Labelled", "Relabelled") for t, _, _ in app.notifications[n0:])
    s.label(135)
    assert "relabelled: 90° -&gt; 135°" in s.labelling.last_md.content
    assert [t for t, _, _ in app.notifications[n0:]] == ["Relabelled"]
    s.undo()
    s.undo()
    s.labelling.auto_cb.value = True
    wait(s)


def test_a_request_that_cuts_a_new_scans_first_run_short_still_fills_its_panels(app):
    s = app.shared
    wait(s)
    ids = app.ws.store.scan_ids("all")
    other = ids[len(ids) // 2] if ids[len(ids) // 2] != s.scan_id else ids[-1]
    with s._prefetch_lock:
        s._prefetched.clear()  # a real load and run, not a prefetched result
    s.go_to(other)
    t0 = time.monotonic()
    while s.loaded_id != other and time.monotonic() - t0 < 30:
        time.sleep(0.001)
    s.layers.budget_num.value = 4000  # while the new scan's first run is under way
    wait(s)
    assert s.ctx.counts["raw"][0] == 4000
    assert f"#{other}" in s.browser.info_md.content and "points" in s.browser.info_md.content


def test_direction_follows_the_shown_scan(app):
    """Found by a hotkey drive: a 0° scan of a loosening sequence was labelled 'tighten' (the
    dropdown's default) and conflicted with the import's record."""
    s, store = app.shared, app.ws.store
    loosen = next(i for i in store.scan_ids("unlabelled") if store.get_scan(i).meta.get("direction") == "loosen")
    tighten = next(i for i in store.scan_ids("unlabelled") if store.get_scan(i).meta.get("direction") == "tighten")
    s.go_to(loosen)
    assert s.labelling.direction_dd.value == "loosen"
    s.go_to(tighten)
    assert s.labelling.direction_dd.value == "tighten"
    s.labelling.auto_cb.value = False
    s.go_to(loosen)
    s.labelling.direction_dd.value = "tighten"  # the annotator overrides it: their choice is stored
    s.label(0)
    assert store.current_label(loosen).direction == "tighten"
    s.go_to(tighten)
    s.go_to(loosen)
    assert s.labelling.direction_dd.value == "tighten"  # a labelled scan shows its label's direction
    s.labelling.auto_cb.value = True
    wait(s)


def test_jump_by_id_and_name(app):
    s = app.shared
    s.browser.jump_text.value = "3"
    s.browser.jump_btn.value = True
    assert s.scan_id == 3
    s.browser.jump_text.value = "f001_s002"
    s.browser.jump_btn.value = True
    assert "f001_s002" in app.ws.store.get_scan(s.scan_id).path
    s.browser.jump_text.value = "no-such-scan"
    s.browser.jump_btn.value = True
    assert any(t == "Not found" for t, _, _ in app.notifications)
    wait(s)


def test_label_button_records_everything_and_advances(app):
    s, store = app.shared, app.ws.store
    s.browser.filter_dd.value = "Unlabelled"
    sid = s.browser.filter_ids[0]
    s.go_to(sid)
    wait(s)
    s.labelling.direction_dd.value = "loosen"
    s.labelling.note_text.value = "toe a bit dirty"
    s.labelling.angle_group.value = "135"
    lab = store.current_label(sid)
    assert (lab.angle_deg, lab.direction, lab.annotator, lab.note) == (135, "loosen", "tester", "toe a bit dirty")
    assert lab.config_hash == config_hash(s.cfg)
    active = store.get_active_model()
    assert lab.model_version == active.version and lab.suggestion_deg is not None and lab.suggestion_std_deg is not None
    assert not lab.blind
    assert s.scan_id != sid  # auto-advance
    assert s.labelling.note_text.value == ""
    assert f"{store.counts().labelled} / " in s.browser.counts_md.content


def test_undo_walks_back_and_returns_to_the_scan(app):
    s, store = app.shared, app.ws.store
    s.browser.filter_dd.value = "Unlabelled"
    a = s.browser.filter_ids[0]
    s.go_to(a)
    s.labelling.angle_group.value = "45"
    b = s.scan_id
    s.labelling.angle_group.value = "90"
    assert store.current_label(a).angle_deg == 45 and store.current_label(b).angle_deg == 90
    s.labelling.undo_btn.value = True
    assert store.current_label(b) is None and s.scan_id == b
    s.labelling.undo_btn.value = True
    assert store.current_label(a) is None and s.scan_id == a
    s.labelling.undo_btn.value = True
    assert any(t == "Nothing to undo" for t, _, _ in app.notifications)
    hist = store.label_history(a)
    assert [e.kind for e in hist] == ["label", "retract"]
    wait(s)


def test_auto_advance_off_unsure_and_flags(app):
    s, store = app.shared, app.ws.store
    s.labelling.auto_cb.value = False
    sid = s.scan_id
    s.labelling.unsure_cb.value = True  # flags the scan shown, now
    assert "unsure" in store.current_flags(sid)
    s.labelling.angle_group.value = "180"
    assert s.scan_id == sid
    assert "unsure" in store.current_flags(sid)
    assert s.labelling.unsure_cb.value is True  # the checkbox shows the scan's flag
    s.labelling.bad_reason.value = "half the clip occluded"
    s.labelling.bad_btn.value = True
    assert store.current_flags(sid)["bad_scan"].reason == "half the clip occluded"
    s.labelling.undo_btn.value = True  # undoes the bad-scan flag
    assert "bad_scan" not in store.current_flags(sid)
    s.labelling.clear_btn.value = True
    assert store.current_flags(sid) == {}
    assert "flag" in s.labelling.history_md.content and "180°" in s.labelling.history_md.content


def test_blind_mode_hides_then_reveals(app):
    s, store = app.shared, app.ws.store
    s.labelling.auto_cb.value = False
    s.browser.filter_dd.value = "Unlabelled"
    s.go_to(s.browser.filter_ids[0])
    wait(s)
    s.labelling.blind_cb.value = True
    assert "hidden" in s.labelling.suggest_md.content
    sid = s.scan_id
    s.labelling.angle_group.value = "225"
    lab = store.current_label(sid)
    assert lab.blind and lab.suggestion_deg is not None
    assert "suggests" in s.labelling.suggest_md.content  # revealed once the label is in


def test_retrain_registers_a_new_model_and_disables_the_button(app):
    s, store = app.shared, app.ws.store
    before = store.get_active_model().version
    s.model.retrain_btn.value = True
    assert s.model.retrain_btn.disabled and s.model.retrain_btn.label == "Training…"
    s.model.retrain_btn.value = True  # a second click while running is refused politely
    app.training.future.result(timeout=120)
    t0 = time.monotonic()
    while app.training.running and time.monotonic() - t0 < 10:
        time.sleep(0.05)
    assert not s.model.retrain_btn.disabled and s.model.retrain_btn.label == "Retrain"
    rec = store.get_active_model()
    assert rec.version == before + 1
    assert rec.metrics["cv"]["rmse_deg"] >= 0 and "rmse_mm" in rec.metrics["cv"]
    assert s.model.train_bar.value == pytest.approx(100.0)
    assert len(s.model.loss_plot.data[0]) >= 2
    assert s.model.parity is not None  # plotly parity plot shown
    assert f"v{rec.version}" in s.model.model_md.content
    assert any(t.startswith(f"Model v{rec.version}") for t, _, _ in app.notifications)
    assert store.get_predictions(rec.version)
    # Older versions stay selectable.
    s.model.model_dd.value = next(o for o in s.model.model_dd.options if o.startswith(f"v{before} "))
    s.model.use_model_btn.value = True
    assert store.get_active_model().version == before
    s.model.parity_btn.value = True


def test_retrain_failure_is_a_notification(app):
    s, store = app.shared, app.ws.store
    # Bad-scan every labelled scan: nothing left to train on.
    for i in [r.scan_id for r in store.training_set()]:
        store.add_flag(i, "bad_scan", "tester", "test")
    s.model.retrain_btn.value = True
    app.training.future.result(timeout=60)
    t0 = time.monotonic()
    while app.training.running and time.monotonic() - t0 < 10:
        time.sleep(0.05)
    assert any(t == "Retrain failed" for t, _, _ in app.notifications)
    assert not s.model.retrain_btn.disabled


def test_picking_point_distance_and_plane(app):
    s = app.shared
    wait(s)
    pts, _ = s.ctx.shown["rod"]
    target = pts[len(pts) // 2]
    origin = np.zeros(3)  # the camera of the scan frame
    s.tools.pick_dd.value = "Point coordinates"
    p = s.pick_ray(origin, target - origin)
    assert p is not None and np.linalg.norm(p - target) < 3.0
    assert "scan frame" in s.tools.pick_md.content and "template frame" in s.tools.pick_md.content
    s.tools.pick_dd.value = "Distance (2 points)"
    s.pick_ray(origin, pts[0] - origin)
    s.pick_ray(origin, pts[-1] - origin)
    assert "distance" in s.tools.pick_md.content and len(s.tools.picks) == 2
    s.tools.pick_dd.value = "Point to bolt-top plane"
    s.pick_ray(origin, target - origin)
    assert "bolt-top plane" in s.tools.pick_md.content
    s.tools.clear_picks_btn.value = True
    assert s.tools.picks == []
    # A click far from every point.
    s.tools.pick_dd.value = "Point coordinates"
    assert s.pick_ray(origin, np.array([1.0, 0.0, 0.0])) is None


def test_exports_csv_and_static_scene(app):
    s = app.shared
    s.tools.csv_btn.value = True
    name, data = app.last_download
    assert name.endswith(".csv")
    header = data.decode().splitlines()[0].split(",")
    assert header[:3] == ["scan_id", "sha256", "path"] and "f199" in header
    s.tools.viser_btn.value = True
    name, data = app.last_download
    assert name.endswith(".viser") and len(data) > 10_000
    s.tools.html_btn.value = True
    name, data = app.last_download
    assert name.endswith(".html") and b"__VISER_EMBED_DATA__" in data


def test_screenshot_without_browser_is_a_notice(app):
    app.shared.tools.shot_btn.value = True
    assert any(t == "Screenshot" for t, _, _ in app.notifications)


def upload(handle, name: str, content: bytes) -> None:
    """What viser does when a browser finishes an upload (the value setter cannot build an UploadedFile)."""
    import viser

    handle._impl.value = viser.UploadedFile(name=name, content=content)
    for cb in handle._impl.update_cb:
        cb(viser.GuiEvent(client=None, client_id=None, target=handle))


def test_upload_imports_and_shows_the_scan(app, tmp_path):

    from cpd_viewer.io import write_ply

    s = app.shared
    p = write_ply(tmp_path / "new_scan.ply", synthetic_scan(90, seed=777))
    n_before = app.ws.store.counts().total
    upload(s.tools.upload_btn, "new scan.ply", p.read_bytes())
    assert app.ws.store.counts().total == n_before + 1
    assert "new_scan" in app.ws.store.get_scan(s.scan_id).path
    wait(s)
    assert s.result.ok
    upload(s.tools.upload_btn, "junk.ply", b"ply\nformat nonsense\n")
    assert any(t == "Upload failed" for t, _, _ in app.notifications)


def test_failed_stage_shows_in_filter_and_diagnostics(app, tmp_path):
    from cpd_viewer.io import write_ply

    s = app.shared
    far = synthetic_scan(0, seed=5) + np.array([400.0, 0, 0])  # fastener out of the ROI
    p = write_ply(tmp_path / "empty_view.ply", far)
    upload(s.tools.upload_btn, "empty_view.ply", p.read_bytes())
    wait(s)
    assert not s.result.ok and "FAIL" in s.pipeline.diag_md.content
    assert app.ws.store.list_scans(ScanFilter(stage_failed=True, config_hash=app.ws.config_hash))
    s.browser.filter_dd.value = "A stage failed"
    assert s.scan_id in s.browser.filter_ids
