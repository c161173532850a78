"""``cpd-viewer synth``: files, manifest, config, determinism across worker counts, refusal to overwrite."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from cpd_viewer.cli import main
from cpd_viewer.io import load_scan
from cpd_viewer.synth import ScannerConfig
from cpd_viewer.synth.dataset import MANIFEST_COLUMNS, generate, read_manifest

TINY = ["--fasteners", "2", "--repeats", "1", "--seed", "5", "--scale", "0.25", "--no-progress"]


@pytest.fixture(scope="module")
def ply_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth_ply")
    assert main(["synth", "--out", str(out), *TINY, "--workers", "2"]) == 0
    return out


def test_synth_writes_scans_manifest_and_config(ply_run):
    rows = read_manifest(ply_run / "manifest.csv")
    assert len(rows) == 2 * 14
    assert list(rows[0]) == list(MANIFEST_COLUMNS)
    assert [r["angle_deg"] for r in rows[:14]] == [
        "0",
        "45",
        "90",
        "135",
        "180",
        "225",
        "270",
        "270",
        "225",
        "180",
        "135",
        "90",
        "45",
        "0",
    ]
    assert {r["fastener_id"] for r in rows} == {"0", "1"}
    for r in rows:
        assert int(r["state"]) == int(r["angle_deg"]) // 45 + 1
        assert abs(float(r["true_angle_deg"]) - int(r["angle_deg"])) <= 2.25
        assert float(r["bolt_travel_mm"]) == pytest.approx(3 * float(r["true_angle_deg"]) / 360, abs=1e-6)
        T = np.array([float(r[f"T{i}{j}"]) for i in range(4) for j in range(4)]).reshape(4, 4)
        assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6) and abs(T[2, 3] - 600) <= 5.1
    gaps = [float(r["arch_gap_mm"]) for r in rows[:7]]
    assert all(np.diff(gaps) < 0) and 0 <= gaps[-1] <= 0.2
    cfg = json.loads((ply_run / "synth_config.json").read_text())
    assert cfg["seed"] == 5 and cfg["n_scans"] == 28 and cfg["scanner"]["scale"] == 0.25
    assert len(cfg["fastener_variations"]) == 2 and cfg["cpd_viewer_version"]
    # every scan reads back: mm, camera frame, the manifest's point count
    for r in rows[::5]:
        s = load_scan(ply_run / r["scan"], units="mm")
        assert s.n_points == int(r["n_points"]) > 50_000
        assert 400 < np.median(s.points[:, 2]) < 650
    assert not list(ply_run.glob(".*"))  # no temporary files left


def test_same_files_whatever_the_worker_count(ply_run, tmp_path):
    out = tmp_path / "one"
    assert main(["synth", "--out", str(out), *TINY, "--workers", "1"]) == 0
    for f in sorted(ply_run.glob("*.ply")) + [ply_run / "manifest.csv"]:
        assert (out / f.name).read_bytes() == f.read_bytes(), f.name


def test_refuses_a_non_empty_directory_unless_forced(ply_run, tmp_path, capsys):
    out = tmp_path / "busy"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert main(["synth", "--out", str(out), *TINY]) == 1
    assert "not empty" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    args = [
        "synth",
        "--out",
        str(out),
        "--fasteners",
        "1",
        "--repeats",
        "1",
        "--scale",
        "0.1",
        "--no-progress",
        "--force",
    ]
    assert main(args) == 0
    assert (out / "notes.txt").read_text() == "mine"  # only our own files are replaced
    assert len(read_manifest(out / "manifest.csv")) == 14


@pytest.mark.parametrize("fmt", ["npy", "pcd"])
def test_organized_formats_keep_the_pixel_grid(tmp_path, fmt):
    out = tmp_path / fmt
    generate(
        out,
        n_fasteners=1,
        repeats=1,
        seed=2,
        fmt=fmt,
        workers=1,
        progress=False,
        truth=True,
        scanner_cfg=ScannerConfig(scale=0.1),
    )
    rows = read_manifest(out / "manifest.csv")
    s = load_scan(out / rows[3]["scan"], units="mm")
    assert s.is_organized and s.organized_shape == (102, 128)
    assert s.n_points == int(rows[3]["n_points"]) and s.n_nonfinite > 0  # NaN holes, as a camera gives them
    truth = np.load(out / rows[3]["scan"].replace(f".{fmt}", "_truth.npz"))
    assert truth["labels"].shape == (102, 128)
    assert ((truth["labels"] > 0).sum()) == s.n_points
    assert truth["centerline_scan"].shape[1] == 3


def test_manifest_is_written_last(tmp_path):
    seen: list[bool] = []
    out = tmp_path / "order"
    generate(
        out,
        n_fasteners=1,
        repeats=1,
        seed=0,
        workers=1,
        progress=False,
        scanner_cfg=ScannerConfig(scale=0.1),
        on_scan=lambda row: seen.append((out / "manifest.csv").exists()),
    )
    assert seen and not any(seen)
    with open(out / "manifest.csv", newline="") as f:
        assert len(list(csv.DictReader(f))) == 14


def test_bad_arguments_are_one_line_errors(tmp_path, capsys):
    assert main(["synth", "--out", str(tmp_path / "x"), "--fasteners", "0", "--no-progress"]) == 1
    assert "fasteners" in capsys.readouterr().err
    assert main(["synth", "--out", str(tmp_path / "x"), "--scale", "9", "--no-progress"]) == 1
    assert "scale" in capsys.readouterr().err
    assert main(["synth", "--out", str(tmp_path / "x"), "--set", "scanner.nope=1", "--no-progress"]) == 1
    assert "no field" in capsys.readouterr().err
