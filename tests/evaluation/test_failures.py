"""A manifest dataset of files where some scans fail: excluded, reported by stage, never zeros."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from cpd_viewer.evaluation import FileDataset, Protocol, RegressionSettings, evaluate_dataset
from cpd_viewer.evaluation.datasets import DatasetError
from cpd_viewer.evaluation.methods import _REGISTRY, FeatureError, Method, register_method, scalar_regressor
from cpd_viewer.io import write_ply
from cpd_viewer.store.features import FeatureCache
from cpd_viewer.synth import PART_ID

from .conftest import eval_config


def _odd_feature(result, reference, template):
    n = result.features.n_centerline
    if n % 2 == 1:
        raise FeatureError(f"odd centerline count {n}")
    return np.array([float(result.features.features.mean())])


@pytest.fixture
def odd_method():
    m = register_method(
        Method(name="test-odd", feature=_odd_feature, regressor=scalar_regressor, version="t1"), replace=True
    )
    yield m
    _REGISTRY.pop("test-odd", None)


@pytest.fixture
def file_dataset(tmp_path, tightening_runs):
    """The 16 shared scans as PLY files + a manifest; one file garbled, one scan without its clip."""
    rows = []
    for r in tightening_runs:
        pts = r.scan.points
        if r.name == "f001_s003_tighten_135_r0":  # the clip removed: the crop must fail
            pts = pts[r.truth.point_labels(r.scan) != PART_ID["rod"]]
        path = tmp_path / f"{r.name}.ply"
        write_ply(path, pts.astype(np.float32))
        rows.append(
            {
                "scan": path.name,
                "fastener_id": r.fastener,
                "angle_deg": r.angle_deg,
                "direction": r.direction,
                "repeat": 0,
                "arch_gap_mm": r.truth.arch_gap_mm,
                "units": "mm",
            }
        )
    (tmp_path / "f000_s002_tighten_090_r0.ply").write_bytes(b"ply\nformat garbage\nend_header\n")
    with open(tmp_path / "manifest.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return tmp_path


def test_failed_scans_are_excluded_and_reported(file_dataset, tmp_path, odd_method):
    ds = FileDataset(file_dataset)
    assert ds.kind == "manifest" and len(ds.items) == 16 and ds.fastener_ids() == ["0", "1"]
    assert ds.reference("1").scan_id == "f001_s000_tighten_000_r0.ply"
    cache = FeatureCache(tmp_path / "cache")
    res = evaluate_dataset(
        ds,
        ["cpd", "icp", "test-odd"],
        cache=cache,
        cfg=eval_config(),
        protocol=Protocol(split="lofo"),
        settings=RegressionSettings(),
        workers=1,
        progress=False,
    )
    cpd, icp, odd = (res["methods"][k] for k in ("cpd", "icp", "test-odd"))
    assert cpd["failures"]["by_stage"] == {"load": 1, "crop": 1}
    # ICP needs only the registration; each fastener's reference scan is not scored against itself
    assert icp["failures"]["by_stage"] == {"load": 1, "reference": 2}
    assert any("f000_s002_tighten_090_r0.ply: load:" in e for e in cpd["failures"]["examples"])
    assert any("f001_s003_tighten_135_r0.ply: crop:" in e for e in cpd["failures"]["examples"])
    assert cpd["n_scans_valid"] == 14 and cpd["n_scans_failed"] == 2 and icp["n_scans_valid"] == 13
    predicted = {row[1] for row in cpd["predictions"]["rows"]}
    assert "f000_s002_tighten_090_r0.ply" not in predicted and "f001_s003_tighten_135_r0.ply" not in predicted
    assert len(cpd["predictions"]["rows"]) == 14  # lofo: every valid scan predicted once
    odd_stages = odd["failures"]["by_stage"]
    assert odd_stages.pop("load") == 1 and odd_stages.pop("crop") == 1
    assert set(odd_stages) <= {"test-odd"} and odd["n_scans_failed"] == 2 + odd_stages.get("test-odd", 0)
    if odd_stages:  # a plugin's FeatureError is a recorded failure with its message
        assert any(": test-odd: odd centerline count" in e for e in odd["failures"]["examples"])
    assert res["extraction"]["failures"]["cpd"]["count"] == 2
    # failures are cached too: a second run computes nothing and reports the same
    before = cache.stats()
    again = evaluate_dataset(
        ds,
        ["cpd", "icp", "test-odd"],
        cache=cache,
        cfg=eval_config(),
        protocol=Protocol(split="lofo"),
        workers=1,
        progress=False,
    )
    assert again["extraction"]["computed"] == 0 and again["extraction"]["failed_now"] == 0
    assert again["extraction"]["scans_loaded"] == 0 and cache.stats() == before
    assert again["methods"]["cpd"]["failures"] == cpd["failures"]


def test_manifest_errors_are_one_line(tmp_path):
    with pytest.raises(DatasetError, match="no manifest.csv"):
        FileDataset(tmp_path)
    (tmp_path / "manifest.csv").write_text("scan,fastener_id\na.ply,1\n")
    with pytest.raises(DatasetError, match="missing column"):
        FileDataset(tmp_path)
    (tmp_path / "manifest.csv").write_text("scan,fastener_id,angle_deg\na.ply,1,30\n")
    with pytest.raises(DatasetError, match="not one of"):
        FileDataset(tmp_path)
    (tmp_path / "manifest.csv").write_text("scan,fastener_id,angle_deg\na.ply,1,45\n")
    with pytest.raises(DatasetError, match="a.ply not found"):
        FileDataset(tmp_path)
