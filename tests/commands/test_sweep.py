"""``cpd-viewer sweep``: the grid's k and p are checked against the config's own ranges before any
work (the run itself: tests/evaluation/test_evaluate_cli.py)."""

from __future__ import annotations

import pytest

from cpd_viewer.cli import main


@pytest.mark.parametrize(
    "grid, message",
    [
        (["--k", "2,16"], "--k 2,16: normals.k must be in 3..64, got 2"),
        (["--k", "6,65"], "--k 6,65: normals.k must be in 3..64, got 65"),
        (["--k", "6,x"], "--k 6,x: normals.k: expected an integer, got 'x'"),
        (["--k", ","], "--k is empty"),
        (["--p", "1,4000"], "--p 1,4000: features.p must be in 2..100000, got 1"),
        (["--p", "4000.5"], "--p 4000.5: features.p: expected an integer, got '4000.5'"),
    ],
)
def test_grid_values_outside_the_field_range_are_one_line(tmp_path, capsys, grid, message):
    cache = tmp_path / "cache"
    assert main(["sweep", "--synth", "2x1", "--cache", str(cache), "--no-progress", *grid]) == 1
    err = capsys.readouterr().err.splitlines()
    assert err == [f"error: {message}"]
    assert not cache.exists()


def test_sweep_set_goes_through_the_same_parser(tmp_path, capsys):
    cache = tmp_path / "cache"
    assert main(["sweep", "--synth", "2x1", "--cache", str(cache), "--set", "plane.nope=1"]) == 1
    assert capsys.readouterr().err.startswith("error: --set plane.nope=1: plane has no field 'nope'")
    assert not cache.exists()
