"""Fixtures for the command tests: a small demo workspace (the demo command's own build) and a
synthetic scan file."""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import pytest

DEMO = {"fasteners": 2, "labelled": 1, "repeats": 1, "scale": 0.25, "seed": 7}
"""The demo build of these tests: 2 synthetic fasteners x 14 states (28 scans), one labelled."""


@pytest.fixture(scope="session")
def demo_template(tmp_path_factory) -> Path:
    """A demo workspace built by ``build_demo`` (read only: use ``demo_dir``); p = 200, a small ensemble."""
    from cpd_viewer.commands.demo import build_demo
    from cpd_viewer.config import PipelineConfig, override
    from cpd_viewer.workspace import TrainingSettings

    return build_demo(
        tmp_path_factory.mktemp("demo") / "ws",
        **DEMO,
        cfg=override(PipelineConfig(), ["features.p=200"]),
        training=TrainingSettings(n_members=2, cv_folds=3, max_iter=60),
        log=lambda m: None,
        progress=False,
    )


@pytest.fixture
def demo_dir(demo_template, tmp_path) -> Path:
    """A private copy of the built demo workspace."""
    import shutil

    dest = tmp_path / "ws"
    shutil.copytree(demo_template, dest)
    return dest


@pytest.fixture
def server():
    import viser

    with contextlib.redirect_stdout(io.StringIO()):
        s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    with contextlib.redirect_stdout(io.StringIO()):
        s.stop()


@pytest.fixture(scope="session")
def scan_file(tmp_path_factory) -> Path:
    """A synthetic WJ-8 scan at 90 degrees (scale 0.25, mm, camera frame) written as binary PLY."""
    import numpy as np

    from cpd_viewer.io import write_ply
    from cpd_viewer.synth import ScannerConfig, make_fastener, scan_fastener

    s = scan_fastener(
        make_fastener(np.random.default_rng(3)), 90, "tighten", np.random.default_rng(4), ScannerConfig(scale=0.25)
    )
    path = tmp_path_factory.mktemp("scan") / "f0_090.ply"
    write_ply(path, s.scan.points)
    return path
