"""Where a figure came from: the machine it was measured on and the commit of the code.

One place for the benchmarks (``bench/``) and the evaluation reports, so every JSON states its
machine the same way.
"""

from __future__ import annotations

import hashlib
import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``; ``platform.processor()`` elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine_info(versions_of: tuple[str, ...] = ()) -> dict[str, Any]:
    """CPU model, cores, RAM (GiB), Python, platform, the load average now, and the versions of
    the named modules that are imported (not importing any)."""
    try:
        ram: float | None = round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1)
    except (ValueError, OSError, AttributeError):
        ram = None
    load = [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None
    out: dict[str, Any] = {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "ram_gib": ram,
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "loadavg": load,
    }
    if versions_of:
        out["versions"] = {n: getattr(sys.modules[n], "__version__", "?") for n in versions_of if n in sys.modules}
    return out


def git_info(path: str | os.PathLike[str] | None = None, *, paths: tuple[str, ...] = ()) -> dict[str, Any]:
    """``{"commit": sha or 'unknown ...', "dirty": bool or None}`` of the checkout holding ``path``
    (default: this package). ``paths`` limits the dirty check to those pathspecs.

    A run from an exported snapshot (``git archive``, no ``.git``) names its commit with the
    ``CPD_VIEWER_COMMIT`` environment variable; it is then reported as not dirty.
    """
    if os.environ.get("CPD_VIEWER_COMMIT"):
        return {"commit": os.environ["CPD_VIEWER_COMMIT"], "dirty": False, "snapshot": True}
    where = Path(path) if path is not None else Path(__file__).resolve().parent
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=where, check=True, timeout=10
        ).stdout.strip()
        st = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no", "--", *paths],
            capture_output=True,
            text=True,
            cwd=where,
            check=True,
            timeout=30,
        ).stdout
        return {"commit": commit, "dirty": bool(st.strip())}
    except (OSError, subprocess.SubprocessError):
        return {"commit": "unknown (not a git checkout)", "dirty": None}


def _code_of(source: bytes) -> bytes:
    """What a module computes, without its layout: the syntax tree without docstrings or other
    bare string statements (comments, formatting and documentation do not change a scan or a
    feature, so they must not invalidate a cache). Source that does not parse is taken as is."""
    import ast

    class _NoDocs(ast.NodeTransformer):
        def visit_Expr(self, node: ast.Expr) -> ast.AST | None:
            if isinstance(node.value, ast.Constant) and isinstance(node.value.value, str):
                return None
            return node

    try:
        tree = ast.parse(source)
    except SyntaxError:
        return source
    return ast.dump(_NoDocs().visit(tree), annotate_fields=False, include_attributes=False).encode()


def source_fingerprint(*modules: str) -> str:
    """16 hex digits over the code of Python packages/modules (e.g. ``cpd_viewer.synth``).

    Keys of cached data include it, so a code change that could change scans or features never
    serves stale results; a change of formatting, comments or docstrings alone keeps the
    fingerprint (it hashes each file's syntax tree without docstrings, ``_code_of``).

    Raises:
        ValueError: A module is not importable.
    """
    import importlib.util

    h = hashlib.sha256()
    for name in modules:
        spec = importlib.util.find_spec(name)
        if spec is None or spec.origin is None:
            raise ValueError(f"no module {name!r}")
        origin = Path(spec.origin)
        files = sorted(origin.parent.rglob("*.py")) if origin.name == "__init__.py" else [origin]
        for f in files:
            rel = f.relative_to(origin.parent).as_posix() if origin.name == "__init__.py" else f.name
            h.update(f"{name}/{rel}\0".encode())
            h.update(_code_of(f.read_bytes()))
    return h.hexdigest()[:16]


FEATURE_CODE_MODULES = (
    "cpd_viewer.descriptors",
    "cpd_viewer.featuresets",
    "cpd_viewer.core",
    "cpd_viewer.pipeline",
    "cpd_viewer.config",
)
"""The sources every cached feature vector depends on (the pipeline stages, their config, and the
descriptors and feature sets computed from a result): in the keys of the workspace's and the
evaluation's feature caches."""


def feature_code_fingerprint() -> str:
    """``source_fingerprint`` of ``FEATURE_CODE_MODULES`` (read from disk on every call)."""
    return source_fingerprint(*FEATURE_CODE_MODULES)


__all__ = [
    "FEATURE_CODE_MODULES",
    "cpu_model",
    "feature_code_fingerprint",
    "git_info",
    "machine_info",
    "source_fingerprint",
]
