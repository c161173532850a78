"""The shared options: --k/--p/--set/--config derived from the config, --help-config, the order
they apply in, and one-line errors naming the option."""

from __future__ import annotations

import argparse
import json

import pytest

from cpd_viewer.cli import build_parser, main
from cpd_viewer.commands.options import (
    PIPELINE,
    PIPELINE_SHORTCUTS,
    add_pipeline_options,
    format_config_help,
    pipeline_config_from_args,
    synth_section,
)
from cpd_viewer.config import (
    PipelineConfig,
    config_fields,
    config_to_dict,
    field_spec,
    override,
)


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="t")
    add_pipeline_options(parser)
    return parser.parse_args(argv)


def test_shortcut_help_comes_from_the_field(capsys):
    with pytest.raises(SystemExit):
        main(["extract", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    for flag, path in PIPELINE_SHORTCUTS:
        spec = field_spec(PipelineConfig, path)
        assert f"{flag} {path.rpartition('.')[2].upper()} {path} ({spec.describe()}): {spec.doc}" in out
    assert "normals.k (int, 3..64, default 16): Neighbours per point" in out


@pytest.mark.parametrize("command", ["extract", "init", "evaluate", "sweep"])
def test_help_config_lists_every_pipeline_field(command, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([command, "--help-config"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    joined = " ".join(out.split())
    for spec in config_fields(PipelineConfig):
        assert f"\n  {spec.name}: {spec.describe()}\n" in out
        assert spec.doc in joined, spec.name
    assert "crop.voxel_size_mm: float, >= 0, default 0.6" in out and "~35 % more" in joined  # % survives argparse
    assert ("set with --synth-set" in out) == (command in ("evaluate", "sweep"))


def test_help_config_of_the_synthetic_scanner():
    out = format_config_help([synth_section("--set")])
    assert out.startswith("synthetic scanner config (cpd_viewer/synth/config.py), set with --set SECTION.FIELD=VALUE:")
    assert "\n  scanner.projector_baseline_mm: float, default 120.0\n" in out
    assert "\n  fastener.arch_lambda_range: tuple[float, float], default (1.0, 1.1)\n" in out
    assert "pipeline config" not in out


def test_the_options_apply_in_order(tmp_path):
    base = override(PipelineConfig(), ["normals.k=8", "features.p=300", "plane.seed=4"])
    cfg_file = tmp_path / "out.json"
    cfg_file.write_text(json.dumps({"scan": "x.ply", "pipeline": config_to_dict(base)}))
    assert pipeline_config_from_args(parse()) == PipelineConfig()
    assert pipeline_config_from_args(parse("--config", str(cfg_file))) == base
    args = parse("--config", str(cfg_file), "--k", "20", "--set", "normals.k=12", "--set", "plane.seed=5")
    cfg = pipeline_config_from_args(args)  # --config, then --set, then the shortcuts
    assert (cfg.normals.k, cfg.features.p, cfg.plane.seed) == (20, 300, 5)
    assert pipeline_config_from_args(parse("--set", "normals.k=12")).normals.k == 12


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--k", "2"], "--k normals.k=2: normals.k must be in 3..64, got 2"),
        (["--k", "many"], "--k normals.k=many: expected an integer, got 'many'"),
        (["--p", "1"], "--p features.p=1: features.p must be in 2..100000, got 1"),
        (["--set", "normals.kk=3"], "--set normals.kk=3: normals has no field 'kk'; known: k, orientation, viewpoint"),
        (["--set", "k=3"], "--set k=3: unknown field 'k'; known: preprocess, registration"),
    ],
)
def test_bad_values_name_the_option(argv, message):
    with pytest.raises(ValueError) as err:
        pipeline_config_from_args(parse(*argv))
    assert str(err.value).startswith(message), str(err.value)


def test_every_pipeline_command_takes_the_same_options():
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name in ("extract", "init", "evaluate"):
        flags = {f for a in sub.choices[name]._actions for f in a.option_strings}
        assert {"--config", "--set", "--k", "--p", "--help-config"} <= flags, name
    sweep = {a.dest: a for a in sub.choices["sweep"]._actions}
    assert {"config", "set", "k", "p"} <= set(sweep) and "normals.k" not in sweep  # sweep's --k is its grid
    assert PIPELINE.root() is PipelineConfig
