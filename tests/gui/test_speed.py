"""What makes the next scan come fast: the prefetch of the scan auto-advance goes to, slider
bursts coalesced to the last value, clouds sent as centred float16 (timings: bench/bench_browser.py)."""

from __future__ import annotations

import time

import numpy as np


def test_the_next_scan_is_prefetched_and_used(app):
    from cpd_viewer.pipeline import run_pipeline

    s = app.shared
    s.browser.filter_dd.value = "Unlabelled"
    assert s.wait_idle(60)
    s.go_to(s.browser.filter_ids[0])
    assert s.wait_idle(60) and s.prefetcher.wait_idle(60)
    nxt = s.labelling.next_after_label(s.scan_id)
    assert nxt is not None and nxt in s._prefetched
    hits = s.prefetch_hits
    s.label(90)  # auto-advance to nxt
    assert s.scan_id == nxt and s.wait_idle(60)
    assert s.prefetch_hits == hits + 1
    fresh = run_pipeline(app.ws.load_scan(nxt), app.ws.template, s.cfg)
    assert np.array_equal(s.result.feature_vector, fresh.feature_vector)
    assert "/scan/raw/points" in app.server.scene._handle_from_node_name


def test_a_config_change_does_not_use_a_stale_prefetch(app):
    s = app.shared
    assert s.wait_idle(60) and s.prefetcher.wait_idle(60)
    nxt = s.labelling.next_after_label(s.scan_id)
    s.pipeline.k_slider.value = 20
    assert s.wait_idle(60)
    s.go_to(nxt)
    assert s.wait_idle(60)
    assert s.result.config.normals.k == 20


def test_a_slider_burst_runs_and_draws_only_the_last_value(app):
    s = app.shared
    assert s.wait_idle(60)
    u0 = s.updates
    for k in range(17, 27):
        s.pipeline.k_slider.value = k
        time.sleep(0.002)
    assert s.wait_idle(60)
    assert s.result.config.normals.k == 26
    assert s.updates - u0 <= 3, f"{s.updates - u0} runs drawn for one burst"
    assert "k=26" in s.pipeline.diag_md.content


def test_hidden_layers_are_sent_only_when_shown(app):
    s = app.shared
    nodes = app.server.scene._handle_from_node_name
    assert s.layers.layer_visible["preprocessed"] is False
    assert "/scan/preprocessed/points" not in nodes and "/scan/normals/lines" not in nodes
    assert "preprocessed" in s.ctx.skipped and s.ctx.counts["preprocessed"][0] == 0
    s.set_layer("preprocessed", True)
    s.set_layer("normals", True)
    assert s.wait_idle(60)
    assert "/scan/preprocessed/points" in nodes and "/scan/normals/lines" in nodes
    assert s.ctx.counts["preprocessed"][0] > 0 and "preprocessed" in s.ctx.shown
