"""``cpd-viewer template`` with bad CAD input: one line naming the file or option, nothing written."""

from __future__ import annotations

import numpy as np
import pytest

from .conftest import T_CAD_TEMPLATE_METRES, cad_args, run_cli

FRAME = "--frame=" + ",".join(f"{v:.12g}" for v in np.linalg.inv(T_CAD_TEMPLATE_METRES).ravel())


@pytest.mark.parametrize(
    "case, expect",
    [
        ("no-block", "missing CAD part(s) insulation_block"),
        ("unknown", "unknown CAD part(s) nut"),
        ("bad-frame", "--frame 'x,y': expected"),
        ("mirror", "mirror image"),
        ("ambiguous", "could be centimetres or inches"),
        ("garbage", "garbage.stl: "),
        ("sideways", "--origin auto: the bolt or base plate has no up-facing faces"),
        ("no-file", "no such mesh file"),
        ("not-mesh", "not a mesh file"),
        ("no-equals", "expected NAME=FILE"),
        ("margin", "--margin 'wobble=1'"),
        ("no-out", "give --out DIR"),
    ],
)
def test_bad_cad_input_is_one_line_and_writes_nothing(case, expect, tmp_path, cad_dirs, capsys):
    files = dict(cad_dirs["metres"])
    args = ["template", "--out", tmp_path / "t"]
    extra: list[str] = [FRAME]
    if case == "no-block":
        files.pop("insulation_block")
    elif case == "unknown":
        files["nut"] = files["bolt"]
    elif case == "bad-frame":
        extra = ["--frame", "x,y"]
    elif case == "mirror":
        extra = ["--frame", "x,y,-z"]
    elif case == "ambiguous":
        files = dict(cad_dirs["inches"])  # 39 inches across: inches? centimetres?
        extra = ["--frame", "x,-z,y"]
    elif case == "garbage":
        (tmp_path / "garbage.stl").write_bytes(b"\x00" * 40 + b"solid nonsense")
        files["bolt"] = tmp_path / "garbage.stl"
    elif case == "sideways":
        extra = []
    elif case == "no-file":
        files["bolt"] = tmp_path / "nope.stl"
    elif case == "not-mesh":
        (tmp_path / "bolt.txt").write_text("1 2 3\n")
        files["bolt"] = tmp_path / "bolt.txt"
    elif case == "margin":
        extra = [FRAME, "--margin", "wobble=1"]
    elif case == "no-out":
        args = ["template"]
    cad = cad_args(files)
    if case == "no-equals":
        cad = ["--cad", str(files["bolt"])]
    assert run_cli([*args, *cad, *extra]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and expect in err, err
    assert not (tmp_path / "t").exists()
