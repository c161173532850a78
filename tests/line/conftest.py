"""Fixtures of the line tests: a small demo workspace with a trained gap-plus model and a
synthetic line of 3 sleepers x 4 fasteners in two inspections (scale 0.25)."""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import pytest

LINE_SLEEPERS = 3
SCALE = 0.25


@pytest.fixture(scope="session")
def model_workspace(tmp_path_factory) -> Path:
    """A workspace (the demo build: 2 fasteners x 14 states, both labelled, p = 200) with a
    trained gap-plus model. Read only: use ``ws_dir``."""
    from cpd_viewer.commands.demo import build_demo
    from cpd_viewer.config import PipelineConfig, override
    from cpd_viewer.workspace import TrainingSettings

    return build_demo(
        tmp_path_factory.mktemp("linews") / "ws",
        fasteners=2,
        labelled=2,
        repeats=1,
        scale=SCALE,
        seed=7,
        cfg=override(PipelineConfig(), ["features.p=200"]),
        training=TrainingSettings(n_members=2, cv_folds=3, max_iter=60),
        log=lambda m: None,
        progress=False,
    )


@pytest.fixture
def ws_dir(model_workspace, tmp_path) -> Path:
    """A private copy of the model workspace."""
    dest = tmp_path / "ws"
    shutil.copytree(model_workspace, dest)
    return dest


@pytest.fixture(scope="session")
def line_dir(tmp_path_factory) -> Path:
    """``synth.line.generate_line``: 3 sleepers x 4 fasteners, two inspections (read only)."""
    from cpd_viewer.synth import ScannerConfig
    from cpd_viewer.synth.line import LineSpec, generate_line

    out = tmp_path_factory.mktemp("line") / "line"
    generate_line(
        out, LineSpec(sleepers=LINE_SLEEPERS), seed=0, scanner_cfg=ScannerConfig(scale=SCALE), workers=2, progress=False
    )
    return out


def manifest_rows(line_dir: Path, inspection: int) -> list[dict[str, str]]:
    """The rows of one inspection's manifest."""
    with open(line_dir / f"inspection-{inspection}" / "manifest.csv", newline="") as f:
        return list(csv.DictReader(f))
