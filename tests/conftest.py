"""Shared fixtures: the real-data folder beside the repository, a seeded rng, the template, and a
small synthetic workspace (built once, copied per test: ``ws_dir``, ``ws``)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent
REALDATA = Path(os.environ.get("CPD_VIEWER_SHARED", REPO.parent / "shared")) / "realdata"
"""../shared/realdata beside the clone (as CI has it), or $CPD_VIEWER_SHARED/realdata."""


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def realdata() -> Path:
    if not REALDATA.is_dir():
        pytest.skip(f"{REALDATA} not found (CI copies ../shared beside the clone; or set CPD_VIEWER_SHARED)")
    return REALDATA


_FAMILY_TEMPLATES: dict[str, object] = {}


def family_template(world_name: str, scale: float = 0.5):
    """The synthetic template of a world's fastener family (built once per session)."""
    from cpd_viewer.synth.template_spec import scanner_for_template, synth_template
    from cpd_viewer.synth.worlds import world

    w = world(world_name)
    key = f"{w.family}|{w.scanner.standoff_mm}|{w.scanner.projector_baseline_mm}|{scale}"
    if key not in _FAMILY_TEMPLATES:
        _FAMILY_TEMPLATES[key] = synth_template(
            w.fastener, name=w.family, scale=scale, **scanner_for_template(w.scanner)
        )
    return _FAMILY_TEMPLATES[key]


SCALE = 0.25
"""Synthetic camera scale of the test scans: 320 x 256 pixels, ~75k points (browser tests stay fast)."""


def build_synthetic_workspace(root: Path) -> Path:
    """The demo builder on a small scale: 3 synthetic fasteners x 14 states, 2 labelled, p = 200."""
    from cpd_viewer.commands.demo import build_demo
    from cpd_viewer.config import PipelineConfig, config_with
    from cpd_viewer.workspace import TrainingSettings

    return build_demo(
        root,
        fasteners=3,
        labelled=2,
        repeats=1,
        scale=SCALE,
        seed=7,
        cfg=config_with(PipelineConfig(), ["features.p=200"]),
        training=TrainingSettings(n_members=2, cv_folds=3, max_iter=60),
        log=lambda m: None,
        progress=False,
    )


@pytest.fixture(scope="session")
def ws_template(tmp_path_factory) -> Path:
    """A built synthetic workspace with features and a trained model (read only: use ``ws_dir``)."""
    return build_synthetic_workspace(tmp_path_factory.mktemp("gui") / "ws")


@pytest.fixture
def ws_dir(ws_template, tmp_path) -> Path:
    """A private copy of the built workspace (tests write labels to it)."""
    dest = tmp_path / "ws"
    shutil.copytree(ws_template, dest)
    return dest


@pytest.fixture
def ws(ws_dir):
    from cpd_viewer.workspace import Workspace

    w = Workspace.open(ws_dir)
    yield w
    w.close()
