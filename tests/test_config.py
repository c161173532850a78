"""The config dataclasses' one override parser, their range metadata and field specs.

Known answers: the default config's hash from before the ranges moved into metadata, the ranges
``__post_init__`` enforced by hand before, and hand-written expected values per field type.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from typing import Literal

import pytest

from cpd_viewer.config import (
    FieldSpec,
    NormalsConfig,
    PipelineConfig,
    PlaneConfig,
    Range,
    RegistrationConfig,
    config_fields,
    config_from_dict,
    config_hash,
    config_to_dict,
    config_with,
    field_spec,
    load_config_file,
    override,
)
from cpd_viewer.synth.config import FastenerConfig, ScannerConfig

DEFAULT_HASH = "13d780f55c2cd231"
"""``config_hash(PipelineConfig())`` before this work: caches, labels and models are keyed by it."""

OLD_RULES = {
    "preprocess.roi_margin_mm": ">= 0",
    "preprocess.flying_pixel_threshold_mm": "> 0",
    "preprocess.flying_pixel_min_neighbors": "0..8",
    "registration.coarse_yaw_range_deg": ">= 0",
    "registration.coarse_yaw_step_deg": "> 0",
    "registration.icp_seed_step_deg": "> 0",
    "registration.coarse_translation_range_mm": ">= 0",
    "registration.scan_points": ">= 1000",
    "registration.scan_voxel_mm": "> 0",
    "registration.outline_cell_mm": "> 0",
    "registration.template_points": ">= 10",
    "registration.max_correspondence_mm": "> 0",
    "registration.max_iterations": ">= 1",
    "registration.min_fitness": "(0, 1]",
    "registration.max_rmse_mm": "> 0",
    "registration.max_tilt_deg": "> 0",
    "crop.voxel_size_mm": ">= 0",
    "crop.min_rod_points": ">= 10",
    "normals.k": "3..64",
    "centerline.rod_radius_mm": "> 0",
    "centerline.refine_iterations": "0..10",
    "centerline.outlier_voxel_mm": "> 0",
    "centerline.min_voxel_count": ">= 1",
    "plane.threshold_mm": "> 0",
    "plane.iterations": ">= 1",
    "plane.min_inliers": ">= 3",
    "features.p": "2..100000",
}
"""Every range the stage configs' ``__post_init__`` checked by hand before it moved to metadata."""


def synth_root() -> dict:
    return {"scanner": ScannerConfig(scale=0.5), "fastener": FastenerConfig()}


# --- a config of every field type, nested three deep (the override is generic) -------------------


@dataclass(frozen=True)
class Leaf:
    flag: bool = False
    """A switch."""

    name: str = "a"
    """Free text."""

    sizes: tuple[int, ...] = ()
    """Any number of integers."""

    mode: Literal[1, 2] = 1
    """An integer choice."""

    ratio: float | None = field(default=0.5, metadata={"range": Range(gt=0, lt=1)})
    """Strictly between 0 and 1, or none."""


@dataclass(frozen=True)
class Mid:
    leaf: Leaf = field(default_factory=Leaf)
    n: int = 1


@dataclass(frozen=True)
class Root:
    mid: Mid = field(default_factory=Mid)
    top: int = 0


# --- the default config and the ranges -------------------------------------------------------------


def test_default_config_hash_is_unchanged():
    assert config_hash(PipelineConfig()) == DEFAULT_HASH
    assert config_hash(config_from_dict({})) == DEFAULT_HASH
    assert config_hash(config_from_dict(config_to_dict(PipelineConfig()))) == DEFAULT_HASH
    # the hashed dict holds field values only (no metadata), nested one level per stage
    assert all(isinstance(v, dict) for v in asdict(PipelineConfig()).values())


def test_ranges_are_the_ones_post_init_checked_by_hand():
    ranges = {s.name: str(s.range) for s in config_fields(PipelineConfig) if s.range is not None}
    assert ranges == OLD_RULES
    choices = {s.name: s.choices for s in config_fields(PipelineConfig) if s.choices}
    assert choices == {"registration.method": ("features", "icp"), "normals.orientation": ("camera", "propagate")}


def _stage(path: str, value):
    section, name = path.split(".")
    cls = type(getattr(PipelineConfig(), section))
    return cls(**{name: value})


@pytest.mark.parametrize(
    "spec", [s for s in config_fields(PipelineConfig) if s.range is not None], ids=lambda s: s.name
)
def test_post_init_and_field_spec_read_the_same_bounds(spec: FieldSpec):
    """At each bound and one step past it, the stage config accepts exactly what the spec says."""
    step = 1 if spec.type is int else 1e-6
    name = spec.name.split(".")[1]
    for bound, exclusive, outward in ((spec.min, spec.min_exclusive, -step), (spec.max, spec.max_exclusive, step)):
        if bound is None:
            continue
        inside = bound - outward if exclusive else bound
        assert spec.range.contains(inside)
        _stage(spec.name, inside)  # accepted by __post_init__
        spec.check(inside)
        for bad in ((bound,) if exclusive else ()) + (bound + outward,):
            with pytest.raises(ValueError) as err:
                _stage(spec.name, bad)
            assert str(err.value).startswith(f"{name} must be ") and str(spec.range) in str(err.value)
            with pytest.raises(ValueError) as err:
                spec.check(bad)
            assert str(err.value).startswith(f"{spec.name} must be ")
    with pytest.raises(ValueError, match=f"^{name} must be "):
        _stage(spec.name, float("nan"))  # NaN is in no range


def test_choices_are_checked_by_post_init():
    with pytest.raises(ValueError, match="method must be one of 'features', 'icp', got 'ransac'"):
        RegistrationConfig(method="ransac")
    with pytest.raises(ValueError, match="orientation must be one of 'camera', 'propagate'"):
        NormalsConfig(orientation="up")


def test_range_describes_itself():
    assert str(Range(ge=3, le=64)) == "3..64" and str(Range(gt=0, le=1)) == "(0, 1]"
    assert str(Range(gt=0.5)) == "> 0.5" and str(Range(lt=2)) == "< 2" and str(Range(ge=0, lt=1)) == "[0, 1)"
    with pytest.raises(ValueError, match="at most one lower bound"):
        Range(ge=0, gt=0)
    with pytest.raises(ValueError, match="x must be a number, got 'a'"):
        Range(ge=0).check("x", "a")


# --- field specs -----------------------------------------------------------------------------------


def test_field_spec_of_k():
    spec = field_spec(PipelineConfig, "normals.k")
    assert spec == FieldSpec(
        name="normals.k",
        type=int,
        default=16,
        min=3,
        max=64,
        choices=None,
        doc="Neighbours per point (the paper's k; the point itself counts as one of them).",
    )
    assert spec.describe() == "int, 3..64, default 16" and not spec.optional
    assert spec.coerce("20") == 20
    with pytest.raises(ValueError, match=r"^normals.k must be in 3..64, got 65$"):
        spec.coerce("65")
    with pytest.raises(ValueError, match=r"^normals.k: expected an integer, got '1.5'$"):
        spec.coerce("1.5")


def test_field_spec_of_other_kinds():
    r = field_spec(PipelineConfig, "centerline.rod_radius_mm")
    assert r.optional and r.default is None and r.min == 0 and r.min_exclusive and r.type_name == "float | None"
    assert r.range == Range(gt=0) and r.coerce("none") is None
    m = field_spec(PipelineConfig, "registration.min_fitness")
    assert (m.min, m.max, m.min_exclusive, m.max_exclusive) == (0, 1, True, False)
    o = field_spec(PipelineConfig, "normals.orientation")
    assert o.choices == ("camera", "propagate") and o.type_name == "'camera' | 'propagate'" and o.range is None
    v = field_spec(PipelineConfig, "normals.viewpoint")
    assert v.type_name == "tuple[float, float, float]" and v.default == (0.0, 0.0, 0.0)
    # an instance gives its own values as defaults; a mapping root works as the synth configs need
    assert field_spec(override(PipelineConfig(), ["normals.k=20"]), "normals.k").default == 20
    s = field_spec(synth_root(), "scanner.scale")
    assert s.default == 0.5 and s.type is float and s.doc.startswith("Resolution factor")


def test_every_field_has_a_doc_and_a_default():
    for root in (PipelineConfig, {"scanner": ScannerConfig, "fastener": FastenerConfig}):
        specs = config_fields(root)
        assert specs and all(s.doc for s in specs), [s.name for s in specs if not s.doc]
    names = [s.name for s in config_fields(PipelineConfig)]
    expected = [
        f"{sec.name}.{f.name}" for sec in fields(PipelineConfig) for f in fields(getattr(PipelineConfig(), sec.name))
    ]
    assert names == expected and len(names) == 32
    assert field_spec(Root, "mid.leaf.ratio").doc == "Strictly between 0 and 1, or none."


@pytest.mark.parametrize(
    "path, message",
    [
        ("normals.kk", "normals.kk: normals has no field 'kk'; known: k, orientation, viewpoint"),
        ("normal.k", "normal.k: PipelineConfig has no field 'normal'; known: preprocess, registration, crop"),
        ("normals", "normals is a section; its fields are normals.{k, orientation, viewpoint}"),
        ("normals.k.x", "normals.k.x: normals.k is a value, not a section"),
    ],
)
def test_field_spec_of_an_unknown_path(path, message):
    with pytest.raises(ValueError) as err:
        field_spec(PipelineConfig, path)
    assert str(err.value).startswith(message)


# --- override: conversion by declared type --------------------------------------------------------


@pytest.mark.parametrize(
    "assignment, path, expected",
    [
        ("normals.k=20", "normals.k", 20),
        ("normals.k= 20 ", "normals.k", 20),
        ("registration.scan_points=1e4", "registration.scan_points", 10000),
        ("plane.threshold_mm=1", "plane.threshold_mm", 1.0),
        ("crop.box_margin_mm=-0.5", "crop.box_margin_mm", -0.5),
        ("centerline.rod_radius_mm=6.5", "centerline.rod_radius_mm", 6.5),
        ("centerline.rod_radius_mm=none", "centerline.rod_radius_mm", None),
        ("centerline.rod_radius_mm=NULL", "centerline.rod_radius_mm", None),
        ("centerline.rod_radius_mm=", "centerline.rod_radius_mm", None),
        ("registration.method=icp", "registration.method", "icp"),
        ("normals.viewpoint=1,2,3", "normals.viewpoint", (1.0, 2.0, 3.0)),
        ("normals.viewpoint=(1, 2, 3.5)", "normals.viewpoint", (1.0, 2.0, 3.5)),
        ("normals.viewpoint=[0,0,-1]", "normals.viewpoint", (0.0, 0.0, -1.0)),
    ],
)
def test_override_converts_text_by_field_type(assignment, path, expected):
    cfg = override(PipelineConfig(), [assignment])
    section, name = path.split(".")
    value = getattr(getattr(cfg, section), name)
    assert value == expected and type(value) is type(expected)
    if isinstance(value, tuple):
        assert all(type(v) is float for v in value)


@pytest.mark.parametrize(
    "assignment, expected",
    [
        ("mid.leaf.flag=yes", {"flag": True}),
        ("mid.leaf.flag=False", {"flag": False}),
        ("mid.leaf.flag=1", {"flag": True}),
        ("mid.leaf.name= b c ", {"name": "b c"}),
        ("mid.leaf.sizes=1,2,3", {"sizes": (1, 2, 3)}),
        ("mid.leaf.sizes=", {"sizes": ()}),
        ("mid.leaf.mode=2", {"mode": 2}),
        ("mid.leaf.ratio=0.25", {"ratio": 0.25}),
        ("mid.leaf.ratio=none", {"ratio": None}),
    ],
)
def test_override_any_nested_dataclass(assignment, expected):
    cfg = override(Root(), [assignment])
    for name, value in expected.items():
        got = getattr(cfg.mid.leaf, name)
        assert got == value and type(got) is type(value)
    assert override(Root(), ["top=5", "mid.n=2"]) == Root(mid=Mid(n=2), top=5)  # a root-level field has no dot


@pytest.mark.parametrize(
    "assignment, message",
    [
        ("normals.k=abc", "--set normals.k=abc: expected an integer, got 'abc'"),
        ("normals.k=16.5", "--set normals.k=16.5: expected an integer, got '16.5'"),
        ("normals.k=2", "--set normals.k=2: normals.k must be in 3..64, got 2"),
        ("features.p=100001", "--set features.p=100001: features.p must be in 2..100000, got 100001"),
        ("plane.threshold_mm=nan", "--set plane.threshold_mm=nan: expected a finite number, got 'nan'"),
        ("plane.threshold_mm=0", "--set plane.threshold_mm=0: plane.threshold_mm must be > 0, got 0.0"),
        (
            "registration.min_fitness=1.5",
            "--set registration.min_fitness=1.5: registration.min_fitness must be in (0, 1]",
        ),
        ("centerline.rod_radius_mm=-1", "--set centerline.rod_radius_mm=-1: centerline.rod_radius_mm must be > 0"),
        (
            "centerline.rod_radius_mm=big",
            "--set centerline.rod_radius_mm=big: expected a finite number or none, got 'big'",
        ),
        (
            "registration.method=ransac",
            "--set registration.method=ransac: expected one of 'features', 'icp', got 'ransac'",
        ),
        (
            "normals.viewpoint=1,2",
            "--set normals.viewpoint=1,2: expected 3 comma-separated values (tuple[float, float, float])",
        ),
        ("normals.viewpoint=1,x,2", "--set normals.viewpoint=1,x,2: expected 3 comma-separated values"),
        ("normals.kk=3", "--set normals.kk=3: normals has no field 'kk'; known: k, orientation, viewpoint"),
        (
            "normal.k=3",
            (
                "--set normal.k=3: unknown section 'normal'; known: preprocess, registration, crop, normals, "
                "centerline, plane, features"
            ),
        ),
        ("normals=3", "--set normals=3: normals is a section; its fields are k, orientation, viewpoint"),
        ("normals.k.x=3", "--set normals.k.x=3: normals.k is a value, not a section"),
        ("normals.k", "--set 'normals.k': expected SECTION.FIELD=VALUE"),
        (".k=3", "--set '.k=3': expected SECTION.FIELD=VALUE"),
    ],
)
def test_override_errors_are_one_line_naming_the_option(assignment, message):
    with pytest.raises(ValueError) as err:
        override(PipelineConfig(), ["features.p=200", assignment])
    text = str(err.value)
    assert text.startswith(message), text
    assert "\n" not in text


@pytest.mark.parametrize(
    "assignment, message",
    [
        ("mid.leaf.flag=maybe", "expected true or false, got 'maybe'"),
        ("mid.leaf.mode=3", "expected one of 1, 2, got '3'"),
        ("mid.leaf.ratio=1", "mid.leaf.ratio must be in (0, 1), got 1.0"),
        ("mid.leaf.sizes=1,a", "expected comma-separated values (tuple[int, ...]), got '1,a'"),
        ("mid.nope=1", "mid has no field 'nope'; known: leaf, n"),
        ("nope.x=1", "unknown section 'nope'; known: mid, top"),
        ("nope=1", "unknown field 'nope'; known: mid, top"),
    ],
)
def test_override_errors_of_other_types(assignment, message):
    with pytest.raises(ValueError) as err:
        override(Root(), [assignment], option="--opt")
    assert str(err.value) == f"--opt {assignment}: {message}"


def test_override_keeps_the_last_value_and_never_mutates():
    base = PipelineConfig()
    cfg = override(base, ["normals.k=20", "features.p=300", "normals.k=24"])
    assert (cfg.normals.k, cfg.features.p) == (24, 300) and base == PipelineConfig()
    assert override(base, []) is base
    assert config_with(base, ["normals.k=24", "features.p=300"]) == cfg
    with pytest.raises(TypeError, match="not one string"):
        override(base, "normals.k=20")  # type: ignore[arg-type]


def test_override_of_the_synthetic_scanner_configs():
    root = synth_root()
    out = override(
        root,
        ["scanner.projector_baseline_mm=0", "fastener.arch_lambda_range=[1.0, 1.05]", "fastener.tube_segments=32"],
        option="--synth-set",
    )
    assert set(out) == {"scanner", "fastener"} and root == synth_root()
    assert out["scanner"] == ScannerConfig(scale=0.5, projector_baseline_mm=0.0)
    assert type(out["scanner"].projector_baseline_mm) is float  # JSON-style 0 -> the declared float
    assert out["fastener"].arch_lambda_range == (1.0, 1.05) and out["fastener"].tube_segments == 32
    # a rule between fields: the section's assignments are applied together, and all are named
    with pytest.raises(ValueError) as err:
        override(root, ["scanner.dropout_start_deg=89"], option="--synth-set")
    assert str(err.value).startswith("--synth-set scanner.dropout_start_deg=89: need 0 < dropout_start_deg")
    both = override(root, ["scanner.dropout_start_deg=89", "scanner.dropout_full_deg=90"])
    assert (both["scanner"].dropout_start_deg, both["scanner"].dropout_full_deg) == (89.0, 90.0)
    with pytest.raises(ValueError, match=r"^--set scanner.nope=1: scanner has no field 'nope'; known: scale, width_px"):
        override(root, ["scanner.nope=1"])
    with pytest.raises(ValueError, match=r"^--set camera.scale=1: unknown section 'camera'; known: scanner, fastener$"):
        override(root, ["camera.scale=1"])
    with pytest.raises(ValueError, match=r"^--set scanner=1: scanner is a section"):
        override(root, ["scanner=1"])


# --- the dict form: config files and workspace.json ------------------------------------------------


def test_config_from_dict_canonicalises_json_values():
    cfg = config_from_dict({"normals": {"k": 20.0, "viewpoint": [0, 0, 0]}, "centerline": {"rod_radius_mm": 6}})
    typed = override(PipelineConfig(), ["normals.k=20", "centerline.rod_radius_mm=6"])
    assert cfg == typed and config_hash(cfg) == config_hash(typed)
    assert type(cfg.normals.k) is int and all(type(v) is float for v in cfg.normals.viewpoint)
    assert type(cfg.centerline.rod_radius_mm) is float
    custom = override(PipelineConfig(), ["normals.k=24", "plane.threshold_mm=0.2", "registration.method=icp"])
    assert config_from_dict(config_to_dict(custom)) == custom
    assert config_from_dict({"plane": {"seed": 3}}, base=custom).plane == PlaneConfig(threshold_mm=0.2, seed=3)


@pytest.mark.parametrize(
    "data, message",
    [
        ({"normals": {"k": True}}, "config: normals.k: expected an integer, got True"),
        ({"normals": {"k": 16.5}}, "config: normals.k: expected an integer, got 16.5"),
        ({"normals": {"k": None}}, "config: normals.k: expected an integer, got None"),
        ({"plane": {"threshold_mm": "thin"}}, "config: plane.threshold_mm: expected a finite number, got 'thin'"),
        ({"normals": {"viewpoint": [0, 0]}}, "config: normals.viewpoint: expected 3 comma-separated values"),
        ({"normals": 3}, "config: normals: normals is a section; its fields are k, orientation, viewpoint"),
        ({"colour": {"k": 3}}, "config: colour.k: unknown section 'colour'; known: preprocess"),
    ],
)
def test_config_from_dict_errors(data, message):
    with pytest.raises(ValueError) as err:
        config_from_dict(data)
    assert str(err.value).startswith(message), str(err.value)


def test_load_config_file(tmp_path):
    custom = override(PipelineConfig(), ["normals.k=24", "features.p=300"])
    bare, wrapped = tmp_path / "bare.json", tmp_path / "out.json"
    bare.write_text(json.dumps(config_to_dict(custom)))
    wrapped.write_text(json.dumps({"scan": "x.ply", "ok": True, "pipeline": config_to_dict(custom)}))
    assert load_config_file(str(bare)) == custom == load_config_file(str(wrapped))
    cases = {
        "missing.json": None,
        "bad.json": "{not json",
        "list.json": "[1, 2]",
        "field.json": '{"normals": {"k": 99}}',
    }
    messages = {
        "missing.json": "cannot read (No such file or directory)",
        "bad.json": "not valid JSON",
        "list.json": "expected a JSON object of config sections",
        "field.json": "normals.k: normals.k must be in 3..64, got 99",
    }
    for name, text in cases.items():
        path = tmp_path / name
        if text is not None:
            path.write_text(text)
        with pytest.raises(ValueError) as err:
            load_config_file(str(path))
        assert str(err.value).startswith(f"{path}: {messages[name]}"), str(err.value)
