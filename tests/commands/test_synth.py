"""``cpd-viewer synth --set`` (and the evaluation's ``--synth-set``): one override parser for the
synthetic scanner's configs (values by declared type, one-line errors before anything is written).
The generator run itself: tests/synth/test_cli.py."""

from __future__ import annotations

import pytest

from cpd_viewer.cli import main
from cpd_viewer.commands.synth import configs_from_sets
from cpd_viewer.evaluation.datasets import synth_configs
from cpd_viewer.synth import FastenerConfig, ScannerConfig

SETS = [
    "scanner.projector_baseline_mm=0",
    "scanner.noise_sigma_range_mm=0.01,0.02",
    "fastener.rod_radius_mm=7",
    "fastener.tube_segments=32",
    "fastener.arch_lambda_range=[1.0, 1.05]",
]


def test_both_commands_build_the_same_typed_configs():
    scanner, fastener = configs_from_sets(SETS, 0.5)
    assert scanner == ScannerConfig(scale=0.5, projector_baseline_mm=0.0, noise_sigma_range_mm=(0.01, 0.02))
    assert fastener == FastenerConfig(rod_radius_mm=7.0, tube_segments=32, arch_lambda_range=(1.0, 1.05))
    assert type(scanner.projector_baseline_mm) is float and type(fastener.rod_radius_mm) is float
    assert type(fastener.tube_segments) is int
    assert synth_configs(SETS, 0.5) == (scanner, fastener)
    assert configs_from_sets([], 1.0) == (ScannerConfig(), FastenerConfig())
    assert configs_from_sets(["scanner.scale=0.25"], 1.0)[0].scale == 0.25  # --set wins over --scale


@pytest.mark.parametrize(
    "assignment, message",
    [
        ("scanner.scale=abc", "--set scanner.scale=abc: expected a finite number, got 'abc'"),
        ("scanner.width_px=12.5", "--set scanner.width_px=12.5: expected an integer, got '12.5'"),
        ("scanner.nope=1", "--set scanner.nope=1: scanner has no field 'nope'; known: scale, width_px, height_px"),
        ("camera.scale=1", "--set camera.scale=1: unknown section 'camera'; known: scanner, fastener"),
        (
            "scanner.noise_sigma_range_mm=0.01",
            "--set scanner.noise_sigma_range_mm=0.01: expected 2 comma-separated values",
        ),
        (
            "scanner.dropout_start_deg=89",
            "--set scanner.dropout_start_deg=89: need 0 < dropout_start_deg < dropout_full_deg",
        ),
        ("fastener.tube_segments=4", "--set fastener.tube_segments=4: tube_segments must be >= 8, got 4"),
    ],
)
def test_synth_set_errors_are_one_line_and_write_nothing(tmp_path, capsys, assignment, message):
    out = tmp_path / "out"
    assert (
        main(["synth", "--out", str(out), "--fasteners", "1", "--repeats", "1", "--no-progress", "--set", assignment])
        == 1
    )
    err = capsys.readouterr().err
    assert err.startswith(f"error: {message}") and len(err.splitlines()) == 1, err
    assert not out.exists()
    with pytest.raises(ValueError) as e:
        synth_configs([assignment], 1.0)
    assert str(e.value).startswith(message.replace("--set", "--synth-set", 1))
