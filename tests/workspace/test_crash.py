"""``kill -9`` during a retrain leaves the store consistent: it opens, passes the integrity check,
has no half-registered model (no row without its whole files), and a new retrain works."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from gui.fastener import build_workspace

from cpd_viewer.store import DB_FILE, LabelStore
from cpd_viewer.workspace import Workspace

CHILD = r"""
import sys, time
from cpd_viewer.workspace import Workspace
import cpd_viewer.model.persist as persist
from cpd_viewer.store import LabelStore

root, stop = sys.argv[1], sys.argv[2]

def hold(marker):
    print(marker, flush=True)
    time.sleep(600)  # the parent kills us here

if stop == "weights":  # the weights file is written, its sidecar is not
    write = persist.write_bytes
    def write_bytes(path, data):
        out = write(path, data)
        if path.suffix == ".pt":
            hold("stop")
        return out
    persist.write_bytes = write_bytes
elif stop == "files":  # both files written, the registry row not yet
    register = LabelStore.register_model
    def register_model(self, **kw):
        hold("stop")
    LabelStore.register_model = register_model
elif stop == "registered":  # the row is in, the predictions are being written
    put = LabelStore.put_predictions
    def put_predictions(self, *a, **kw):
        hold("stop")
    LabelStore.put_predictions = put_predictions

ws = Workspace.open(root)
def progress(p):
    print(p.phase, flush=True)
ws.retrain(progress=progress)
print("finished", flush=True)
"""


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    return build_workspace(tmp_path_factory.mktemp("crash") / "ws", fasteners=2, labelled=2)


def _kill_retrain(root: Path, stop: str, marker: str) -> list[str]:
    """Run a retrain in a child process and SIGKILL it when it prints ``marker``."""
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(root), stop],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        bufsize=1,
    )
    lines = []
    deadline = time.monotonic() + 300
    try:
        while time.monotonic() < deadline:
            line = proc.stdout.readline().strip()
            if not line and proc.poll() is not None:
                raise AssertionError(f"child ended before {marker!r}: {lines} {proc.stderr.read()}")
            lines.append(line)
            if line == marker:
                os.kill(proc.pid, signal.SIGKILL)
                break
        else:
            raise AssertionError(f"no {marker!r} within 300 s: {lines}")
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        proc.stdout.close()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    return lines


@pytest.mark.parametrize(
    "stop, marker, new_rows",
    [
        ("none", "cv", 0),  # mid cross-validation
        ("weights", "stop", 0),  # between the weights file and its sidecar
        ("files", "stop", 0),  # both files, no registry row yet
        ("registered", "stop", 1),  # the row is in, predictions being written
    ],
)
def test_kill_9_during_a_retrain_leaves_the_store_consistent(built, tmp_path: Path, stop, marker, new_rows) -> None:
    root = tmp_path / "ws"
    shutil.copytree(built, root)
    with LabelStore(root / DB_FILE) as s:
        before = [m.version for m in s.list_models()]
        labels = s.counts().labelled
    _kill_retrain(root, stop, marker)
    with LabelStore(root / DB_FILE) as s:
        assert s.integrity_check() == "ok"
        assert s.counts().labelled == labels
        versions = [m.version for m in s.list_models()]
    assert versions[: len(before)] == before and len(versions) == len(before) + new_rows
    ws = Workspace.open(root)
    assert ws.check_models() == {}  # every row has its whole files (weights match the sidecar)
    for v in versions:
        assert ws.load_model(v).n_features_in_ == 200
    if stop == "weights":  # an unregistered weights file without its sidecar may stay behind ...
        assert any(p.suffix == ".pt" and not p.with_suffix(".json").exists() for p in ws.models_dir.iterdir())
    res = ws.retrain()  # ... and does not get in the way of the next retrain
    assert res.version == max(versions) + 1 and ws.check_models() == {}
    assert ws.active_model().version == res.version
    x = np.random.default_rng(0).uniform(0, 30, (3, 200))
    assert np.isfinite(ws.load_model().predict(x)).all()
    ws.close()
