"""Fixtures for the app tests: a small hand-made workspace (built once, copied per test), servers."""

from __future__ import annotations

import contextlib
import io
import shutil
from pathlib import Path

import pytest

from .fastener import make_scan, make_template

ANGLES = (0, 45, 90, 135, 180, 225, 270)


def build_workspace(root: Path, *, fasteners: int = 3, labelled: int = 2, step: float = 1.3, features: bool = True,
                    train: bool = True) -> Path:
    """A workspace of hand-made scans: ``fasteners`` x 7 states, the first ``labelled`` labelled."""
    from cpd_viewer.config import PipelineConfig, config_with
    from cpd_viewer.io import write_ply
    from cpd_viewer.workspace import TrainingSettings, Workspace

    src = root.parent / f"{root.name}_src"
    src.mkdir(parents=True, exist_ok=True)
    make_template(src / "tpl")
    rows = ["scan,fastener_id,angle_deg,state,direction,repeat"]
    for f in range(fasteners):
        for i, a in enumerate(ANGLES):
            name = f"f{f:02d}_{i:02d}_{a:03d}.ply"
            write_ply(src / name, make_scan(a, seed=1000 * f + i, step=step))
            rows.append(f"{name},f{f:02d},{a},{i + 1},{'tighten' if i % 2 == 0 else 'loosen'},0")
    (src / "manifest.csv").write_text("\n".join(rows) + "\n")
    cfg = config_with(PipelineConfig(), ["features.p=200"])
    ws = Workspace.init(root, template=src / "tpl", cfg=cfg,
                        training=TrainingSettings(n_members=2, cv_folds=3, max_iter=60))
    keep = {f"f{f:02d}" for f in range(labelled)}
    ws.import_manifest(src / "manifest.csv", label=lambda r: r["fastener_id"] in keep)
    if features:
        ws.compute_features(workers=1)
    if train:
        ws.retrain()
    ws.close()
    return root


@pytest.fixture(scope="session")
def ws_template(tmp_path_factory) -> Path:
    """A built workspace with features and a trained model (do not write to it: use ``ws_dir``)."""
    return build_workspace(tmp_path_factory.mktemp("gui") / "ws")


@pytest.fixture
def ws_dir(ws_template, tmp_path) -> Path:
    """A private copy of the built workspace (tests write labels to it)."""
    dest = tmp_path / "ws"
    shutil.copytree(ws_template, dest)
    # The template directory is referenced by absolute path: keep using the shared one.
    return dest


@pytest.fixture
def ws(ws_dir):
    from cpd_viewer.workspace import Workspace

    w = Workspace.open(ws_dir)
    yield w
    w.close()


@pytest.fixture
def server():
    import viser

    with contextlib.redirect_stdout(io.StringIO()):
        s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    with contextlib.redirect_stdout(io.StringIO()):
        s.stop()


@pytest.fixture
def app(server, ws):
    """The app with one server-wide session (callbacks get client None)."""
    from cpd_viewer.gui.app import ViewerApp

    a = ViewerApp(server, ws, per_client=False, annotator="tester")
    assert a.shared is not None
    assert a.shared.wait_idle(60)
    yield a
    a.close()


@pytest.fixture
def client_app(server, ws):
    """The app in per-client mode (sessions appear when fake or real browsers connect)."""
    from cpd_viewer.gui.app import ViewerApp

    a = ViewerApp(server, ws, per_client=True, annotator="tester")
    yield a
    a.close()
