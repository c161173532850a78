"""The Template tab (issue 9, section 5), headless: regions over the scan, moved by their numbers
or their gizmo, the live check, a saved new version (the old one stays, features record it)."""

from __future__ import annotations

import json

import numpy as np

from cpd_viewer.templates.edit import handle_point


def wait(tab, s):
    assert s.wait_idle(60) and tab.worker.wait_idle(60)
    return tab.last


def test_moving_a_region_changes_the_rod_and_the_verdict(app):
    s = app.shared
    tab = s.template_tab
    assert s.wait_idle(60) and tab.last is None  # off by default: nothing checked or drawn
    tab.live_cb.value = True
    first = wait(tab, s)
    assert first is not None and tab.base.name == "WJ-8"
    rod0 = first.metrics["rod"]["points_full"]
    assert first.metrics["leakage"]["by_part_full"]["insulation_block"] == 0
    assert "insulation_block" in tab.region_dd.options and tab.region_dd.options[-1].startswith("bolt_top")
    tab.region_dd.value = "insulation_block"
    tab.move_vec.value = (0.0, 0.0, -12.0)  # the block's top now passes into the rod set
    moved = wait(tab, s)
    assert moved.metrics["rod"]["points_full"] > rod0 + 500
    assert moved.status == "fail" and any("insulation_block" in r for r in moved.reasons)
    assert "FAIL" in tab.check_md.content
    # the gizmo does the same: dragged back up 12 mm, the region is where it was
    i = tab.selected
    h = handle_point(tab.base.crop_boxes[i])
    tab.gizmo_moved(h, (1.0, 0.0, 0.0, 0.0))
    back = wait(tab, s)
    assert back.metrics["rod"]["points_full"] == rod0 and tuple(tab.move_vec.value) == (0.0, 0.0, 0.0)
    # a rotation by the gizmo turns the box into an oriented box
    q = (np.cos(np.radians(5) / 2), 0.0, 0.0, np.sin(np.radians(5) / 2))
    tab.gizmo_moved(h, q)
    assert tab.draft().crop_boxes[i].kind == "obox" and abs(tab.yaw_num.value - 5.0) < 1e-6
    wait(tab, s)
    tab.reset_region()
    assert wait(tab, s).metrics["rod"]["points_full"] == rod0


def test_save_as_a_new_version(app, ws):
    s = app.shared
    tab = s.template_tab
    assert s.wait_idle(60) and tab.last is None  # off by default: nothing checked or drawn
    tab.live_cb.value = True
    wait(tab, s)
    shipped = tab.base.path
    before = (shipped / "template.json").read_text()
    tab.region_dd.value = "rail_foot #19"
    tab.grow_num.value = 0.5
    wait(tab, s)
    out = tab.save_version()
    assert out is not None and out == ws.root / "templates" / "WJ-8-v1"
    assert (shipped / "template.json").read_text() == before  # the old version stays
    saved = json.loads((out / "template.json").read_text())
    assert saved["name"] == "WJ-8" and saved["meta"]["edited_from"] == str(shipped)
    assert ws.type_templates.dir_of("WJ-8") == str(out) and ws.template.path == out
    wait(tab, s)
    assert s.template_used.path == out and tab.base.path == out
    # features computed from now on record the version they came from
    sid = s.scan_id
    ws.compute_features([sid], workers=1)
    e = ws.cache.get(ws.store.get_scan(sid).sha256, ws.config_hash)
    assert e.diagnostics["template_fingerprint"] == ws.type_templates.fingerprint("WJ-8")
    # a second save is another directory
    tab.region_dd.value = "insulation_block"
    tab.grow_num.value = 0.25
    wait(tab, s)
    assert tab.save_version() == ws.root / "templates" / "WJ-8-v2" and out.is_dir()


def test_the_tab_costs_nothing_until_turned_on_and_an_edit_turns_it_on(app):
    s = app.shared
    tab = s.template_tab
    assert s.wait_idle(60) and tab.worker.wait_idle(60)
    assert not tab.live and tab.last is None and tab.checks == 0 and tab.gizmo is None
    s.next()
    assert s.wait_idle(60) and tab.worker.wait_idle(60) and tab.checks == 0  # another scan: still nothing
    tab.region_dd.value = "insulation_block"  # choosing a region to edit turns it on
    assert tab.live
    wait(tab, s)
    assert tab.checks == 1 and tab.last is not None and tab.gizmo is not None
    tab.live_cb.value = False  # off again: the gizmo goes, nothing more is checked
    assert tab.gizmo is None
    n = tab.checks
    s.next()
    assert s.wait_idle(60) and tab.worker.wait_idle(60) and tab.checks == n
