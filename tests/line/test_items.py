"""What a batch runs over: manifests with positions, folders, scan files, recorded inspections."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cpd_viewer.line.items import (
    BatchInputError,
    is_manifest,
    read_items,
    workspace_items,
)
from cpd_viewer.store import LabelStore, LinePosition


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_manifest_positions_identity_and_metadata(tmp_path):
    m = _write(
        tmp_path / "m.csv",
        "scan,inspection,line,track,km,sleeper,side,position,fastener_id,reference,"
        "reference_angle_deg,truth\n"
        "a.ply,i1,L1,1,12.0006,1,left,field,,1,270,7\n"
        "sub/b.ply,,L1,1,12.0012,2,left,gauge,F-9,0,,5\n"
        "c.ply,,,,,,,,,,,\n",
    )
    items = read_items([m], inspection="fallback", inspected_at="2026-01-01")
    assert [i.inspection for i in items] == ["i1", "fallback", "fallback"]
    assert items[0].fastener_key == "L1/1/12.000600/1/left/field" and items[0].reference is True
    assert items[0].reference_angle_deg == 270.0 and items[1].reference_angle_deg is None
    assert items[0].position == LinePosition("L1", "1", 12.0006, 1, "left", "field") and items[0].meta == {"truth": 7}
    assert items[1].fastener_key == "F-9" and items[1].path == str((tmp_path / "sub" / "b.ply").resolve())
    assert items[2].fastener_key == "c" and not items[2].position.known  # no id, no position: the file
    assert items[0].source == f"{m}:2" and items[2].inspected_at == "2026-01-01"


@pytest.mark.parametrize(
    "row, problem",
    [
        ("a.ply,twelve", r"m.csv:2: km must be a number, got 'twelve'"),
        (",12", r"m.csv:2: no scan file named"),
    ],
)
def test_bad_manifest_rows_are_one_line_errors_naming_the_line(tmp_path, row, problem):
    m = _write(tmp_path / "m.csv", f"scan,km\n{row}\n")
    with pytest.raises(BatchInputError, match=problem) as err:
        read_items([m])
    assert "\n" not in str(err.value)


def test_bad_reference_value_and_missing_columns(tmp_path):
    with pytest.raises(BatchInputError, match="reference must be 1/0"):
        read_items([_write(tmp_path / "m.csv", "scan,reference\na.ply,maybe\n")])
    with pytest.raises(BatchInputError, match=r"m2.csv:2: a reference scan needs its known state: reference_angle_deg"):
        read_items([_write(tmp_path / "m2.csv", "scan,reference\na.ply,1\n")])
    with pytest.raises(BatchInputError, match="lists no scans"):
        read_items([_write(tmp_path / "e.csv", "scan,km\n")])
    with pytest.raises(BatchInputError, match="no such file or directory"):
        read_items([tmp_path / "nope"])


def test_folders_files_and_csv_point_clouds(tmp_path):
    from cpd_viewer.io import write_ply

    d = tmp_path / "scans"
    (d / "deep").mkdir(parents=True)
    pts = np.random.default_rng(0).normal(size=(50, 3))
    write_ply(d / "f03_tight.ply", pts)
    write_ply(d / "deep" / "x.ply", pts)
    _write(d / "cloud.csv", "x,y,z\n" + "\n".join(f"{a},{b},{c}" for a, b, c in pts) + "\n")
    _write(d / "manifest.csv", "scan\nf03_tight.ply\n")
    assert is_manifest(d / "manifest.csv") and not is_manifest(d / "cloud.csv")
    items = read_items([d], inspection="i")
    assert sorted(i.fastener_key for i in items) == ["cloud", "deep/x", "f03"]  # the manifest is not a scan
    (tmp_path / "empty").mkdir()
    with pytest.raises(BatchInputError, match="no scan files"):
        read_items([tmp_path / "empty"])
    one = read_items([d / "deep" / "x.ply", d / "deep" / "x.ply"])
    assert len(one) == 1  # listed twice for the same inspection and fastener: once


def test_workspace_items_rerun_recorded_inspections(tmp_path):
    store = LabelStore(tmp_path / "cpd_viewer.sqlite")
    try:
        ids = store.add_scans(
            [
                {"path": "scans/a.ply", "sha256": "a" * 64, "fastener_id": "f0"},
                {"path": "/abs/b.ply", "sha256": "b" * 64, "units": "m"},
            ]
        )
        items = workspace_items(store)
        assert [(i.fastener_key, i.inspection, i.units) for i in items] == [("f0", None, "auto"), ("b", None, "m")]
        assert items[0].path == str(tmp_path / "scans" / "a.ply")
        fid = store.put_line_fasteners([("k", LinePosition(km=1.0))])["k"]
        store.put_inspection("i1")
        store.put_inspection_scans("i1", [(fid, ids[1], None)])
        (item,) = workspace_items(store)
        assert (item.fastener_key, item.inspection, item.reference, item.path) == ("k", "i1", False, "/abs/b.ply")
        with pytest.raises(BatchInputError, match="no inspection 'i9' \\(recorded: i1\\)"):
            workspace_items(store, "i9")
    finally:
        store.close()
