"""Reading CAD input: frames from text, files and JSON; units a file declares (glTF is metres)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cpd_viewer.errors import TemplateError
from cpd_viewer.templates.mesh_io import (
    load_assembly,
    load_frame,
    load_meshes,
    parse_cad_args,
)


def test_frames_from_text_files_and_json(tmp_path):
    T, what = load_frame("x,-z,y")
    assert what.startswith("axis mapping") and np.allclose(T[:3, :3] @ [0, 1, 0], [0, 0, 1])
    M = np.eye(4)
    M[:3, 3] = [1.5, -2.0, 3.0]
    T, what = load_frame(" ".join(map(str, M.ravel())))
    assert np.allclose(T, M) and what == "4x4 T_template_cad"
    (tmp_path / "f.json").write_text(json.dumps({"T_template_cad": M.tolist()}))
    assert np.allclose(load_frame(str(tmp_path / "f.json"))[0], M)
    (tmp_path / "f.txt").write_text("-y, x, z\n")
    assert np.allclose(load_frame(str(tmp_path / "f.txt"))[0][:3, :3] @ [1, 0, 0], [0, 1, 0])
    (tmp_path / "bad.json").write_text("[[1, 0], [0, 1]]")
    with pytest.raises(TemplateError, match="bad.json"):
        load_frame(str(tmp_path / "bad.json"))
    with pytest.raises(ValueError, match="16 numbers"):
        load_frame("1 2 3")
    assert parse_cad_args(["bolt=a.stl", "bolt=b.stl", "clip=c.ply"])["bolt"][1].name == "b.stl"


def test_a_glb_is_metres_by_definition(tmp_path, hexflange):
    from cpd_viewer.templates.synth_cad import export_meshes

    files = export_meshes(hexflange.fastener, tmp_path, units="m", fmt="glb")
    meshes, hint = load_meshes(files["bolt"])
    assert hint == "m" and meshes and np.ptp(meshes[0].vertices, axis=0).max() < 0.1
    asm = load_assembly({n: [f] for n, f in files.items()})  # no units given: the files say metres
    assert {u["units"] for u in asm.meta["units"].values()} == {"m"}
    assert asm.meta["origin"]["mode"].startswith("auto")
    from cpd_viewer.synth import make_fastener

    top = max(float(np.asarray(m.vertices)[:, 2].max()) for m in asm.parts["bolt"])
    assert top == pytest.approx(make_fastener(None, hexflange.fastener).bolt_top_z0, abs=1e-3)  # mm above the plate
    with pytest.raises(ValueError, match="metres"):
        export_meshes(hexflange.fastener, tmp_path / "x", units="mm", fmt="glb")
