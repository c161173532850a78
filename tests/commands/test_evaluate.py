"""``cpd-viewer evaluate``: its config options fail in one line before any work (the evaluation
itself, end to end: tests/evaluation/test_evaluate_cli.py)."""

from __future__ import annotations

import pytest

from cpd_viewer.cli import main


@pytest.mark.parametrize(
    "extra, message",
    [
        (
            ["--synth-set", "fastener.nope=1"],
            ("--synth-set fastener.nope=1: fastener has no field 'nope'; known: head_shape, head_radius_mm"),
        ),
        (["--synth-set", "scanner.scale=0"], "--synth-set scanner.scale=0: scale must be in [0.05, 4], got 0.0"),
        (["--k", "100"], "--k normals.k=100: normals.k must be in 3..64, got 100"),
        (["--set", "features.p=x"], "--set features.p=x: expected an integer, got 'x'"),
        (["--prefetch-k", "8,2"], "--prefetch-k 8,2: normals.k must be in 3..64, got 2"),
    ],
)
def test_config_errors_name_the_option_and_do_nothing(tmp_path, capsys, extra, message):
    cache = tmp_path / "cache"
    assert main(["evaluate", "--synth", "2x1", "--cache", str(cache), "--no-progress", *extra]) == 1
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {message}"), err
    assert not cache.exists()
