"""Several fastener types in one workspace (issue 9, section 6): each scan's type maps to a
template; features use it and record its version; one pooled model with a type indicator; the
queue serves the type with the fewest labels; the evaluation's manifest-to-templates mapping."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from gui.fastener import make_scan, make_template

from cpd_viewer.config import PipelineConfig, config_with
from cpd_viewer.io import write_ply
from cpd_viewer.model import TrainingSettings
from cpd_viewer.workspace import Workspace, WorkspaceError
from cpd_viewer.workspace.types import (
    manifest_fastener_types,
    parse_template_pairs,
    templates_for_manifest,
    type_indicator,
)


def second_type(out: Path) -> Path:
    """The hand-made template under another name (a second fastener type)."""
    make_template(out)
    spec = json.loads((out / "template.json").read_text())
    spec["name"] = "handmade-b"
    (out / "template.json").write_text(json.dumps(spec))
    return out


@pytest.fixture
def mixed(tmp_path):
    """A workspace with two fastener types and a manifest of 8 scans (2 fasteners x 2 angles each)."""
    a = tmp_path / "tpl-a"
    make_template(a)
    b = second_type(tmp_path / "tpl-b")
    ws = Workspace.init(
        tmp_path / "w",
        template=a,
        templates={"handmade-b": str(b)},
        cfg=config_with(PipelineConfig(), ["features.p=200"]),
        features="cpd",
        training=TrainingSettings(n_members=1, cv_folds=2),
    )
    src = tmp_path / "in"
    src.mkdir()
    rows = ["scan,fastener_id,angle_deg,direction,fastener_type"]
    k = 0
    for t in ("", "handmade-b"):
        for f in range(2):
            for a_deg in (0, 270):
                name = f"s{k}.ply"
                write_ply(src / name, make_scan(a_deg, seed=k, step=1.4))
                rows.append(f"{name},{t or 'a'}{f},{a_deg},tighten,{t}")
                k += 1
    (src / "manifest.csv").write_text("\n".join(rows) + "\n")
    yield ws, src / "manifest.csv"
    ws.close()


def test_types_are_in_workspace_json_and_the_manifest(mixed, tmp_path):
    ws, manifest = mixed
    assert ws.fastener_types == ("handmade", "handmade-b")
    data = json.loads((ws.root / "workspace.json").read_text())
    assert set(data["templates"]) == {"handmade-b"} and data["template_fingerprints"]["handmade-b"]
    r = ws.import_manifest(manifest)
    assert len(r.added) == 8 and not r.errors
    types = [ws.store.get_scan(i).fastener_type for i in r.added]
    assert types == ["handmade"] * 4 + ["handmade-b"] * 4
    assert ws.template_of(r.added[5]).name == "handmade-b" and ws.template_of(r.added[0]).name == "handmade"
    again = Workspace.open(ws.root)
    assert again.fastener_types == ("handmade", "handmade-b")
    again.close()
    # a type with no template is that row's error, the others go in
    bad = manifest.parent / "bad.csv"
    bad.write_text(
        manifest.read_text().replace("s7.ply,handmade-b1,270,tighten,handmade-b", "s7.ply,x,270,tighten,vossloh")
    )
    other = Workspace.init(tmp_path / "w2", template=ws.template_dir)
    r2 = other.import_manifest(bad)
    assert len(r2.added) == 4  # the default type's rows
    assert any("'handmade-b' has no template" in e for e in r2.errors)
    assert any("'vossloh' has no template" in e for e in r2.errors)
    other.close()


def test_features_use_each_scans_template_and_record_its_version(mixed):
    ws, manifest = mixed
    ids = ws.import_manifest(manifest).added
    rep = ws.compute_features(workers=1)
    assert rep.computed == 8 and rep.failed == 0, rep
    for i in ids:
        s = ws.store.get_scan(i)
        e = ws.cache.get(s.sha256, ws.config_hash)
        t = ws.type_templates.key(s.fastener_type)
        assert e.diagnostics["template"] == t
        assert e.diagnostics["template_fingerprint"] == ws.type_templates.fingerprint(t)
    # a new version of one type's template: its scans' features are computed again, the others kept
    d = Path(ws.type_templates.dir_of("handmade-b"))
    spec = json.loads((d / "template.json").read_text())
    spec["meta"] = {"version": 2}
    (d / "template.json").write_text(json.dumps(spec))
    ws2 = Workspace.open(ws.root)
    rep2 = ws2.compute_features(workers=1)
    assert rep2.computed == 4 and rep2.cached == 4
    ws2.close()


def test_one_pooled_model_with_a_type_indicator(mixed):
    ws, manifest = mixed
    ids = ws.import_manifest(manifest).added
    res = ws.retrain()
    assert res.metrics["fastener_types"] == ["handmade", "handmade-b"]
    model = ws.load_model(res.version)
    p = len(ws.cpd_features_of(ids[0]))
    assert model.n_features_in_ == p + 2  # the features and the one-hot type
    ta = ws.training_arrays()
    assert np.array_equal(ta.X[:, -2:].sum(axis=1), np.ones(len(ta.y)))
    assert all(ws.suggestion(i) is not None for i in ids)
    # a workspace with a third type cannot use it
    ws.add_template("handmade-c", second_type(ws.root.parent / "tpl-c"))
    assert ws.fastener_types == ("handmade", "handmade-b", "handmade-c")
    assert "fastener types" in ws.incompatibility(ws.store.get_model(res.version))
    assert ws.active_model() is None


def test_the_queue_serves_the_type_with_fewest_labels(mixed):
    ws, manifest = mixed
    ids = ws.import_manifest(manifest, label=lambda row: row["fastener_type"] == "").added
    nxt = ws.next_useful()
    assert ws.store.get_scan(nxt).fastener_type == "handmade-b"
    ws.store.add_label(nxt, 0, "tighten", "me", ws.config_hash)
    assert ws.store.get_scan(ws.next_useful()).fastener_type == "handmade-b"
    assert len(ids) == 8


def test_one_type_workspaces_are_unchanged(tmp_path):
    a = tmp_path / "tpl"
    make_template(a)
    ws = Workspace.init(tmp_path / "w", template=a)
    assert ws.fastener_types == ("handmade",)
    assert "templates" not in json.loads((ws.root / "workspace.json").read_text())
    assert ws.type_columns([1, 2]).shape == (2, 0)
    ws.add_template("handmade", a)  # the default type's template: replaced (here by itself)
    assert ws.fastener_types == ("handmade",) and ws.settings.templates == {}
    ws.close()
    ws2 = Workspace.init(tmp_path / "w3", template=a, templates={"handmade": str(second_type(tmp_path / "b"))})
    with pytest.raises(WorkspaceError, match="default template's name"):
        ws2.fastener_types  # noqa: B018
    ws2.close()


def test_the_evaluations_mapping(tmp_path):
    b = second_type(tmp_path / "b")
    rows = [
        {"scan": "a.ply", "fastener_type": ""},
        {"scan": "b.ply", "fastener_type": "handmade-b"},
        {"scan": "c.ply", "fastener_type": "WJ-8"},
    ]
    assert manifest_fastener_types(rows) == [None, "handmade-b", "WJ-8"]
    tpls = templates_for_manifest(rows, {"handmade-b": b})
    assert tpls[None].name == "WJ-8" and tpls["WJ-8"] is tpls[None] and tpls["handmade-b"].name == "handmade-b"
    with pytest.raises(ValueError, match="fastener type 'hex' has no template; give --template hex=DIR"):
        templates_for_manifest([{"fastener_type": "hex"}], {}, where="m.csv")
    assert parse_template_pairs(["d", "x=e"]) == ("d", {"x": "e"})
    with pytest.raises(ValueError, match="given twice"):
        parse_template_pairs(["x=a", "x=b"])
    assert type_indicator(["b", "a", "b"], ["a", "b"]).tolist() == [[0, 1], [1, 0], [0, 1]]
    with pytest.raises(ValueError, match="not one of"):
        type_indicator(["c"], ["a", "b"])


def test_init_command_takes_type_pairs(tmp_path, capsys):
    from cpd_viewer.cli import main

    a, b = tmp_path / "a", second_type(tmp_path / "b")
    make_template(a)
    assert main(["init", str(tmp_path / "w"), "--template", str(a), "--template", f"handmade-b={b}"]) == 0
    assert "fastener types handmade, handmade-b" in capsys.readouterr().out
    assert Workspace.open(tmp_path / "w").fastener_types == ("handmade", "handmade-b")
