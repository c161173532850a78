"""The package's layering (README "Architecture"): a module imports only its own layer and the layers below.

Read from the source with ``ast``, so lazy imports inside functions and ``TYPE_CHECKING`` imports count
too: a lazy import hides the cost of a dependency, not the dependency.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

import cpd_viewer

ROOT = Path(cpd_viewer.__file__).parent

LAYERS: list[set[str]] = [
    # 0: the base files every layer may use
    {"__init__", "types", "config", "config_spec", "errors", "atomic", "jsonable", "provenance", "scan"},
    # 1: the pure compute stages (numpy / scipy / open3d)
    {"core"},
    # 2: files in and out, templates, the synthetic scanner, the pipeline and our features
    {"io", "template", "synth", "pipeline", "descriptors", "featuresets"},
    # 3: the model (torch), persistence, extraction workers, the experiments, template building
    {"model", "store", "extraction", "evaluation", "templates"},
    # 4: a workspace on disk: the one object the apps open
    {"workspace"},
    # 5: line scale: batches over many workspaces' scans, inspections, reports
    {"line"},
    # 6: the web app: draws results and sends intents
    {"gui"},
    # 7: the command line
    {"commands", "cli", "__main__"},
]
LAYER_OF = {unit: i for i, units in enumerate(LAYERS) for unit in units}

ALLOWED: set[tuple[str, str]] = set()
"""(importing module, imported module) pairs that may cross upwards: none today."""


def _unit(module: str) -> str:
    """``cpd_viewer.store.events`` -> ``store``; ``cpd_viewer`` -> ``__init__``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _module_of(path: Path) -> tuple[str, str]:
    """(dotted module name, the package its relative imports start from)."""
    parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
        return ".".join(parts), ".".join(parts)
    return ".".join(parts), ".".join(parts[:-1])


def _imports(path: Path, prefix: str = "cpd_viewer") -> list[tuple[str, int]]:
    """Every module under ``prefix`` that ``path`` imports, with the line, anywhere in the file."""
    _, package = _module_of(path)
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                names = [".".join(base + ([node.module] if node.module else []))]
            else:
                names = [node.module or ""]
        else:
            continue
        out += [(n, node.lineno) for n in names if n == prefix or n.startswith(prefix + ".")]
    return out


FILES = sorted(ROOT.rglob("*.py"))


def test_every_top_level_module_has_a_layer():
    units = {_unit(_module_of(f)[0]) for f in FILES}
    assert units - set(LAYER_OF) == set(), "add the new module or package to LAYERS (and to the README picture)"
    assert set(LAYER_OF) - units == set(), "LAYERS names a module that is gone"


@pytest.mark.parametrize("path", FILES, ids=[str(f.relative_to(ROOT)) for f in FILES])
def test_no_module_imports_a_higher_layer(path: Path):
    module, _ = _module_of(path)
    here = _unit(module)
    up = [
        f"line {line}: {name} (layer {LAYER_OF[_unit(name)]}) from layer {LAYER_OF[here]}"
        for name, line in _imports(path)
        if LAYER_OF.get(_unit(name), -1) > LAYER_OF[here] and (module, name) not in ALLOWED
    ]
    assert up == [], f"{module} imports upwards: " + "; ".join(up)


def test_the_checker_sees_relative_lazy_and_type_checking_imports(tmp_path: Path, monkeypatch):
    # a fake cpd_viewer/core/x.py importing upwards three ways must yield all three names
    pkg = tmp_path / "cpd_viewer" / "core"
    pkg.mkdir(parents=True)
    src = pkg / "x.py"
    src.write_text(
        "from typing import TYPE_CHECKING\n"
        "from ..store import LabelStore\n"
        "if TYPE_CHECKING:\n    from cpd_viewer.gui.session import Session\n"
        "def f():\n    import cpd_viewer.model.net\n"
    )
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path / "cpd_viewer")
    names = sorted(n for n, _ in _imports(src))
    assert names == ["cpd_viewer.gui.session", "cpd_viewer.model.net", "cpd_viewer.store"]
    assert [LAYER_OF[_unit(n)] for n in names] == [6, 3, 3]


ONLY_IN = {"torch": "model", "viser": "gui"}
"""Third-party packages one layer owns: torch only in ``model``, viser only in ``gui``."""


@pytest.mark.parametrize("package", sorted(ONLY_IN))
def test_torch_only_in_model_and_viser_only_in_gui(package: str):
    owner = ONLY_IN[package]
    found = [
        f"{f.relative_to(ROOT)}:{line}"
        for f in FILES
        if _unit(_module_of(f)[0]) != owner
        for _, line in _imports(f, package)
    ]
    assert found == [], f"{package} imported outside cpd_viewer/{owner}: {found}"
