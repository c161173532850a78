"""``cpd-viewer demo``: the build's marker, reuse of a finished demo, refusal of a foreign directory."""

from __future__ import annotations

import argparse
import json

import pytest

from cpd_viewer.commands import demo
from cpd_viewer.errors import CpdError

from .conftest import DEMO


def test_demo_marker_and_reuse(demo_dir, capsys):
    info = json.loads((demo_dir / demo.MARKER).read_text())
    assert info["scans"] == 28 and info["labelled"] == 14 and info["fasteners"] == 2
    assert info["labelled_fasteners"] == ["0"] and info["feature_set"] == "gap-plus" and info["feature_failures"] == 0
    assert not (demo_dir / demo.BUILDING).exists()
    args = argparse.Namespace(
        workspace=str(demo_dir),
        rebuild=False,
        no_serve=True,
        host="127.0.0.1",
        port=0,
        shared=False,
        annotator=None,
        features="gap-plus",
        **DEMO,
    )
    assert demo.run(args) == 0
    assert "using the demo" in capsys.readouterr().err
    assert json.loads((demo_dir / demo.MARKER).read_text()) == info  # reused, not rebuilt


def test_demo_refuses_a_foreign_directory(tmp_path):
    (tmp_path / "precious.txt").write_text("not a demo")
    with pytest.raises(CpdError, match="not a cpd_viewer demo"):
        demo.build_demo(tmp_path, fasteners=1, labelled=1, scale=0.1)
    assert (tmp_path / "precious.txt").exists()


def test_demo_command_refuses_a_foreign_directory_in_one_line(tmp_path, capsys):
    from cpd_viewer.cli import main

    (tmp_path / "precious.txt").write_text("not a demo")
    assert main(["demo", "--workspace", str(tmp_path), "--no-serve"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: {tmp_path}: not empty and not a cpd_viewer demo; choose another --workspace"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["precious.txt"]
