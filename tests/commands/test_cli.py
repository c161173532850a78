"""``cpd-viewer`` itself: every command module is listed and registered, ``--help`` imports nothing
heavy, and errors become one line on stderr."""

from __future__ import annotations

import importlib
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

import cpd_viewer.commands
from cpd_viewer import cli
from cpd_viewer.commands import info
from cpd_viewer.errors import CpdError

REPO = Path(__file__).resolve().parents[2]
HEAVY = {"numpy", "scipy", "open3d", "torch", "viser", "numba", "trimesh", "laspy", "matplotlib", "plotly"}
"""What ``--help`` must not import (numpy alone takes ~0.1 s; torch and open3d seconds)."""


def imported_top_level(*argv: str) -> tuple[set[str], subprocess.CompletedProcess]:
    """Top-level packages ``python -X importtime -m cpd_viewer ARGV`` imported."""
    proc = subprocess.run(
        [sys.executable, "-X", "importtime", "-m", "cpd_viewer", *argv],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    names = {
        line.rsplit("|", 1)[1].strip().split(".")[0]
        for line in proc.stderr.splitlines()
        if line.startswith("import time:") and "|" in line
    }
    names.discard("imported package")  # the header line
    return names, proc


def test_importtime_sees_the_heavy_imports():
    """The probe works: a command that runs loads numpy (so an empty result below means something)."""
    names, proc = imported_top_level("info", str(REPO / "nope.ply"))
    assert proc.returncode == 1 and "numpy" in names and "cpd_viewer" in names


@pytest.mark.parametrize(
    "argv",
    [
        ("--help",),
        ("extract", "--help"),
        ("synth", "--help"),
        ("evaluate", "--help"),
        ("sweep", "--help"),
        ("demo", "--help"),
        ("serve", "--help"),
        ("extract", "--help-config"),
    ],
)
def test_help_imports_nothing_heavy(argv):
    names, proc = imported_top_level(*argv)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "usage: cpd-viewer" in proc.stdout or "pipeline config" in proc.stdout
    assert not HEAVY & names, sorted(HEAVY & names)


def test_every_command_module_is_listed():
    modules = {m.name for m in pkgutil.iter_modules(cpd_viewer.commands.__path__)}
    commands = {n for n in modules if hasattr(importlib.import_module(f"cpd_viewer.commands.{n}"), "register")}
    assert set(cli.COMMANDS) == commands and len(cli.COMMANDS) == len(set(cli.COMMANDS))
    assert cli.COMMANDS[:4] == ("info", "synth", "template", "extract")
    assert all(m.__name__ == f"cpd_viewer.commands.{n}" for m, n in zip(cli.SUBCOMMANDS, cli.COMMANDS, strict=True))


def test_top_level_help_lists_every_command(capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    names = [("import" if n == "import_scans" else n) for n in cli.COMMANDS]
    assert all(f"\n    {n} " in out for n in names), out
    assert cli.main([]) == 2 and "usage: cpd-viewer" in capsys.readouterr().out


@pytest.mark.parametrize(
    "raised, status, line",
    [
        (ValueError("a bad value\n  on two lines"), 1, "error: a bad value on two lines"),
        (CpdError("x.ply: no x/y/z fields"), 1, "error: x.ply: no x/y/z fields"),
        (
            FileNotFoundError(2, "No such file or directory", "x.ply"),
            1,
            "error: [Errno 2] No such file or directory: 'x.ply'",
        ),
        (KeyboardInterrupt(), 130, "interrupted"),
    ],
)
def test_errors_are_one_line_without_traceback(monkeypatch, capsys, raised, status, line):
    def run(args):
        raise raised

    monkeypatch.setattr(info, "run", run)
    assert cli.main(["info", "x.ply"]) == status
    captured = capsys.readouterr()
    assert captured.err.splitlines() == [line] and captured.out == ""


def test_other_exceptions_are_bugs_and_propagate(monkeypatch):
    def run(args):
        raise RuntimeError("a bug")

    monkeypatch.setattr(info, "run", run)
    with pytest.raises(RuntimeError, match="a bug"):
        cli.main(["info", "x.ply"])
