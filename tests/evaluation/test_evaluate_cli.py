"""``cpd-viewer evaluate`` and ``sweep`` end to end on a tiny virtual synthetic dataset."""

from __future__ import annotations

import json

import pytest

from cpd_viewer.cli import main
from cpd_viewer.evaluation.extract import code_fingerprint
from cpd_viewer.provenance import source_fingerprint
from cpd_viewer.store.features import FeatureCache

from .conftest import EVAL_SETS

SYNTH = ["--synth", "3x1", "--scale", "0.2", "--seed", "0"]
SETS = [a for s in EVAL_SETS for a in ("--set", s)]
METHODS = ("cpd", "icp", "gap", "centerline-icp", "gap-plus", "cpd-plus")  # the default list


_AT_START: dict[str, tuple[str, str]] = {}


def _sources() -> tuple[str, str]:
    return code_fingerprint(), source_fingerprint("cpd_viewer.synth", "cpd_viewer.scan")


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    _AT_START["sources"] = _sources()
    root = tmp_path_factory.mktemp("eval")
    args = [
        "evaluate",
        *SYNTH,
        "--split",
        "lofo",
        "--cache",
        str(root / "cache"),
        "--json",
        str(root / "out.json"),
        "--report",
        str(root / "report"),
        "--no-progress",
        "--workers",
        "2",
        "--prefetch-k",
        "8",
        *SETS,
    ]
    assert main(args) == 0
    return root, args, json.loads((root / "out.json").read_text())


def test_json_has_the_documented_schema(first_run, capsys):
    _, _, res = first_run
    assert res["format"] == "cpd_viewer.evaluation/1"
    for key in (
        "command",
        "created_at",
        "commit",
        "dirty",
        "machine",
        "dataset",
        "pipeline",
        "config_hash",
        "protocol",
        "regression",
        "extraction",
        "methods",
        "paper",
    ):
        assert key in res, key
    assert res["dataset"]["kind"] == "synth-virtual" and res["dataset"]["n_scans"] == 42
    assert res["protocol"]["split"] == "lofo" and res["protocol"]["repetitions"] == 3
    assert [s["test_fasteners"] for s in res["protocol"]["splits"]] == [["f000"], ["f001"], ["f002"]]
    assert list(res["methods"]) == list(METHODS)
    assert res["paper"]["table4_rmse_states"]["cpd"] == 0.2196
    for m in res["methods"].values():
        assert m["n_scans_valid"] + m["n_scans_failed"] == 42
        for metric in ("rmse_states", "rmse_deg", "rmse_mm"):
            assert set(m["summary"][metric]) == {"mean", "std", "min", "max"}
        s = m["summary"]["rmse_states"]
        assert s["min"] <= s["mean"] <= s["max"]
        assert m["summary"]["rmse_mm"]["mean"] == pytest.approx(m["summary"]["rmse_deg"]["mean"] * 3.0 / 360)
        assert [p["state"] for p in m["per_state"]] == list(range(1, 8))
        assert set(m["per_direction"]) == {"tighten", "loosen"}
        assert len(m["repetitions"]) == 3 and all("metrics" in r and "regressor" in r for r in m["repetitions"])
        assert m["predictions"]["columns"][:3] == ["rep", "scan_id", "fastener"]
        assert m["predictions"]["columns"][-4:] == ["ambiguous", "neighbour_spread_deg", "novel", "unbounded"]
        assert all(len(row) == len(m["predictions"]["columns"]) for row in m["predictions"]["rows"])
        amb = [row[-4] for row in m["predictions"]["rows"]]
        assert m["big_errors"]["n_ambiguous_predictions"] == sum(amb)
        unb = [row[-1] for row in m["predictions"]["rows"]]
        assert m["big_errors"]["n_unbounded_predictions"] == sum(unb)
        for r in m["repetitions"]:  # the bound is the same for every prediction of one fit
            rows = [row for row in m["predictions"]["rows"] if row[0] == r["rep"]]
            assert all(row[-1] == r.get("unbounded") for row in rows)
            assert r.get("unbounded") == (r.get("error_bound_deg") is not None and r["error_bound_deg"] > 90.0)
        assert len(m["predictions"]["rows"]) == m["n_scans_valid"]  # lofo: each scan once
        assert m["summary"]["best_repetition"] in (0, 1, 2)
    assert res["methods"]["icp"]["repetitions"][0]["regressor"]["chosen"] in ("net", "linear", "isotonic")


def test_report_and_figures_are_written(first_run):
    root, _, res = first_run
    rep = root / "report"
    text = (rep / "report.md").read_text()
    assert res["command"] in text and "Intel" in text or "cores" in text
    pngs = sorted(p.name for p in rep.glob("*.png"))
    for name in (
        "rmse_per_repetition.png",
        "per_state_rmse.png",
        "residual_vs_direction.png",
        "pred_vs_true_all.png",
        *(f"pred_vs_true_best_worst_{m}.png" for m in METHODS),
    ):
        assert name in pngs
        assert f"]({name})" in text
        assert (rep / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(rep.glob(".*"))  # no temporary files left


def test_second_run_computes_nothing(first_run, capsys):
    root, args, res = first_run
    cache_dir = root / "cache"
    with FeatureCache(cache_dir) as c:
        before = c.stats()
    out2 = root / "out2.json"
    args2 = [a if a != str(root / "out.json") else str(out2) for a in args]
    assert main(args2) == 0
    res2 = json.loads(out2.read_text())
    with FeatureCache(cache_dir) as c:
        after = c.stats()
    if _sources() != _AT_START["sources"]:  # cache keys include them: a concurrent edit means new keys
        pytest.skip("cpd_viewer core/synth sources changed while the test ran")
    assert after == before
    ex = res2["extraction"]
    assert (
        ex["computed"] == 0 and ex["scans_loaded"] == 0 and ex["cached"] == ex["n_entries"] == 42 * (len(METHODS) + 1)
    )  # + the prefetched k
    for name in METHODS:  # deterministic: the same predictions
        assert res2["methods"][name]["predictions"] == res["methods"][name]["predictions"]


def test_sweep_reuses_the_prefetched_k(first_run, capsys):
    root, _, _ = first_run
    out = root / "sweep.json"
    assert (
        main(
            [
                "sweep",
                *SYNTH,
                "--cache",
                str(root / "cache"),
                "--k",
                "8,16",
                "--p",
                "200,500",
                "--test-fasteners",
                "1",
                "--repetitions",
                "2",
                "--json",
                str(out),
                "--report",
                str(root / "sweep"),
                "--no-progress",
                "--set",
                "registration.max_rmse_mm=2.0",
            ]
        )
        == 0
    )
    res = json.loads(out.read_text())
    if _sources() != _AT_START["sources"]:
        pytest.skip("cpd_viewer core/synth sources changed while the test ran")
    assert res["format"] == "cpd_viewer.sweep/1" and res["extraction"]["computed"] == 0
    assert set(res["cells"]) == {"200,8", "500,8", "200,16", "500,16"}
    assert all(len(c["per_repetition_states"]) == 2 for c in res["cells"].values())
    assert (root / "sweep" / "sweep_heatmap.png").exists() and "| 8 |" in (root / "sweep" / "sweep.md").read_text()
    printed = capsys.readouterr().out
    assert "CPD RMSE (states)" in printed


def test_bad_input_is_one_line(capsys, tmp_path):
    assert main(["evaluate", "--synth", "0x1", "--cache", str(tmp_path)]) == 1
    assert main(["evaluate", str(tmp_path / "nope"), "--cache", str(tmp_path)]) == 1
    assert main(["evaluate", "--synth", "2x1", "--methods", "cpd,magic", "--cache", str(tmp_path)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("error: ") for line in err)
    assert "unknown method 'magic'" in err[-1]


def test_report_redraws_from_json(first_run, capsys):
    root, _, res = first_run
    assert main(["evaluate", "--from-json", str(root / "out.json"), "--report", str(root / "redraw")]) == 0
    text = (root / "redraw" / "report.md").read_text()
    assert res["command"] in text and '"format": "cpd_viewer.evaluation/1"' in text  # the schema is in the report
    assert (root / "redraw" / "per_state_rmse.png").exists()
    assert "per-state RMSE" in capsys.readouterr().out
