"""Evaluation across worlds: floors, reference-relative methods, train on one world / test on another."""

from __future__ import annotations

import numpy as np
import pytest

from cpd_viewer.evaluation import Protocol
from cpd_viewer.evaluation.floors import FLOOR_OF, seen_centerline
from cpd_viewer.evaluation.worlds import evaluate_worlds, with_floors, world_template
from cpd_viewer.store.features import FeatureCache
from cpd_viewer.synth.worlds import world


@pytest.fixture(scope="module")
def robustness(tmp_path_factory):
    cache = FeatureCache(tmp_path_factory.mktemp("worlds-cache"))
    return evaluate_worlds(
        ["default", "hex-flange/default"],
        ["gap-plus", "rel-top", "top", "cpd-ridge"],
        n_fasteners=3,
        repeats=1,
        cache=cache,
        scale=0.25,
        protocol=Protocol(split="lofo"),
        cross=[("default", "hex-flange/default")],
        workers=2,
        progress=False,
    ), cache


def test_every_method_has_its_floor_and_the_floor_is_a_perfect_measurement(robustness):
    res, _ = robustness
    for w in ("default", "hex-flange/default"):
        ms = res["worlds"][w]["methods"]
        for m in ("gap-plus", "rel-top", "top", "cpd-ridge"):
            assert ms[m]["floor"] == FLOOR_OF[m] and ms[m]["floor_rmse_states"] is not None
            assert ms[m]["above_floor_states"] == pytest.approx(
                ms[m]["summary"]["rmse_states"]["mean"] - ms[m]["floor_rmse_states"]
            )
        # the truth methods see no pipeline: nothing fails
        assert ms["truth-gap"]["n_scans_failed"] == 0
        # the bolt top's change since the reference is the bolt travel: near perfect, as its floor
        assert ms["rel-top"]["summary"]["rmse_states"]["mean"] < 0.1
        assert abs(ms["rel-top"]["above_floor_states"]) < 0.05
        # each fastener's reference scan is left out of the relative method's scoring
        assert ms["rel-top"]["failures"]["by_stage"].get("reference") == 3
        # the absolute top height carries the fasteners' head/washer/clip tolerances: worse
        assert ms["top"]["summary"]["rmse_states"]["mean"] > ms["rel-top"]["summary"]["rmse_states"]["mean"]
        assert ms["gap-plus"]["big_errors"]["unflagged"] == 0
        # each prediction is checked for an ambiguous feature value (a monotonic signal: never)
        assert ms["rel-top"]["big_errors"]["n_ambiguous_predictions"] == 0


def test_train_on_one_world_test_on_another(robustness):
    res, _ = robustness
    (row,) = res["cross"]
    assert (row["train"], row["test"]) == ("default", "hex-flange/default")
    rel = row["methods"]["rel-top"]
    assert rel["n_train"] == 39 and rel["n_test"] == 39
    assert rel["metrics"]["rmse_states"] < 0.1  # the travel is the travel, whatever the head
    # CPD's sorted distances of another fastener type are unlike anything trained on: flagged novel
    cr = row["methods"]["cpd-ridge"]
    assert cr["big_errors"]["n_novel_predictions"] >= 0.5 * cr["n_test"]
    assert rel["big_errors"]["n_novel_predictions"] == 0  # the bolt travel is the same kind of number


def test_world_templates(robustness, tmp_path):
    _, cache = robustness
    assert world_template(world("default"), tmp_path).name == "WJ-8"  # the shipped one
    b = world_template(world("wj8/default/b"), tmp_path)
    assert b.nominal_T_scan_template[2, 3] == 480.0 and b.path is not None and b.path.is_relative_to(tmp_path)
    hex_tpl = world_template(world("hex-flange/default"), cache.root)
    assert hex_tpl.path is not None and (hex_tpl.path / "template.json").is_file()
    assert {r.name for r in hex_tpl.crop_boxes} == {"bolt", "base_plate", "insulation_block", "rail_foot"}


def test_seen_centerline_leaves_out_what_the_washer_hides():
    from cpd_viewer.synth import ScannerConfig, make_fastener, scan_fastener
    from cpd_viewer.template import load_template

    tpl = load_template()
    s = scan_fastener(make_fastener(None), 90, "tighten", np.random.default_rng(0), ScannerConfig(scale=0.25))
    c = seen_centerline(s.truth, tpl)
    assert 0.6 * len(s.truth.centerline_template) < len(c) < len(s.truth.centerline_template)
    assert np.hypot(c[:, 0], c[:, 1]).min() > 27.0  # nothing under the washer


def test_with_floors_adds_each_once():
    assert with_floors(["gap", "gap-plus", "icp"]) == ["gap", "gap-plus", "icp", "truth-gap"]
