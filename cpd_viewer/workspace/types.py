"""Fastener types: each scan's type maps to a template (workspace.json, manifests, the evaluation).

A line runs several fastener types (a WJ-8 here, a hex-flange variant there); each scan records
its ``fastener_type`` (the store's scans table; a manifest's ``fastener_type`` column on
import, else the workspace's default type: its ``template``'s name), and each type maps to a
template directory (``workspace.json``: ``template`` for the default type, ``templates`` for the
others). Features are computed with the scan's own type's template and record which template
version (its files' fingerprint) they came from; a model is pooled over the types with a
one-hot type indicator appended to its inputs when the workspace has more than one type
(:func:`type_indicator`); the labelling queue serves the type with the fewest labels first.

:func:`templates_for_manifest` is the evaluation's entry: the template of every type a
manifest names, from ``TYPE=DIR`` pairs (``evaluate --template TYPE=DIR``,
:func:`parse_template_pairs`).
"""

from __future__ import annotations

import os
import threading
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .settings import WorkspaceError, template_fingerprint

if TYPE_CHECKING:
    from cpd_viewer.store import TrainingArrays
    from cpd_viewer.template import Template

TYPE_COLUMN = "fastener_type"
"""The manifest column (and the scans table's) holding each scan's fastener type."""


def parse_template_pairs(items: Iterable[str], *, option: str = "--template") -> tuple[str | None, dict[str, str]]:
    """``["DIR", "TYPE=DIR", ...]`` -> (the default template dir or None, {type: dir}).

    A bare ``DIR`` is the default type's template (None: the shipped WJ-8); the pairs map the
    other types.

    Raises:
        ValueError: An empty type or directory, a type given twice, two bare directories.
    """
    default: str | None = None
    pairs: dict[str, str] = {}
    for it in items:
        name, sep, d = it.partition("=")
        if not sep:
            if default is not None:
                raise ValueError(f"{option} {it!r}: a second default template (give the others as TYPE=DIR)")
            default = it
            continue
        name, d = name.strip(), d.strip()
        if not name or not d:
            raise ValueError(f"{option} {it!r}: expected DIR or TYPE=DIR")
        if name in pairs:
            raise ValueError(f"{option} {it!r}: fastener type {name!r} given twice")
        pairs[name] = d
    return default, pairs


def manifest_fastener_types(rows: Iterable[Mapping[str, Any]]) -> list[str | None]:
    """Each manifest row's fastener type (the ``fastener_type`` column; None when empty or absent)."""
    return [(str(r.get(TYPE_COLUMN) or "").strip() or None) for r in rows]


class TypeTemplates:
    """Fastener type -> template directory, each template loaded once (thread-safe).

    Args:
        dirs: Type -> template directory (None: the shipped WJ-8).
        default: The type of scans that record none (a key of ``dirs``).
    """

    def __init__(self, dirs: Mapping[str, str | None], default: str) -> None:
        if default not in dirs:
            raise ValueError(f"default fastener type {default!r} has no template")
        self.dirs = dict(dirs)
        self.default = default
        self._loaded: dict[str, Template] = {}
        self._lock = threading.Lock()

    @property
    def types(self) -> tuple[str, ...]:
        """The types, the default first, then by name."""
        return (self.default, *sorted(t for t in self.dirs if t != self.default))

    def key(self, fastener_type: str | None) -> str:
        """The type a scan's recorded type stands for (None: the default).

        Raises:
            WorkspaceError: A type with no template.
        """
        t = self.default if fastener_type in (None, "") else str(fastener_type)
        if t not in self.dirs:
            raise WorkspaceError(
                f"fastener type {t!r} has no template (known: {', '.join(self.types)}); add one with "
                f"`cpd-viewer init WORKSPACE --template {t}=DIR`"
            )
        return t

    def dir_of(self, fastener_type: str | None) -> str | None:
        """The template directory of a type."""
        return self.dirs[self.key(fastener_type)]

    def template(self, fastener_type: str | None) -> Template:
        """The template of a type (loaded on first use)."""
        from cpd_viewer.template import load_template

        t = self.key(fastener_type)
        with self._lock:
            if t not in self._loaded:
                self._loaded[t] = load_template(self.dirs[t])
            return self._loaded[t]

    def fingerprint(self, fastener_type: str | None) -> str | None:
        """16 hex digits over the type's template files (its version)."""
        return template_fingerprint(self.dir_of(fastener_type))


def templates_for_manifest(
    rows: Iterable[Mapping[str, Any]],
    pairs: Mapping[str, str | os.PathLike[str] | None],
    default: str | os.PathLike[str] | None = None,
    *,
    where: str = "manifest",
) -> dict[str | None, Template]:
    """The template of every fastener type a manifest's rows name (the evaluation's mapping).

    Args:
        rows: The manifest rows (dicts; the ``fastener_type`` column, empty = the default).
        pairs: Type -> template directory (``evaluate --template TYPE=DIR``).
        default: Template of rows without a type (None: the shipped WJ-8). A type that is not in
            ``pairs`` but is the default template's name maps to it too.
        where: The manifest, for messages.

    Returns:
        Type (None for rows without one) -> Template, for the types the rows use.

    Raises:
        ValueError: A type with no template (one line naming the manifest, the type and the fix).
    """
    from cpd_viewer.template import load_template

    types = set(manifest_fastener_types(rows))
    out: dict[str | None, Template] = {}
    base: Template | None = None
    for t in sorted(types, key=lambda x: (x is not None, x or "")):
        if t is not None and t in pairs:
            out[t] = load_template(pairs[t])
            continue
        if base is None:
            base = load_template(default)
        if t is None or t == base.name:
            out[t] = base
        else:
            raise ValueError(f"{where}: fastener type {t!r} has no template; give --template {t}=DIR")
    return out


def type_indicator(row_types: Sequence[str], types: Sequence[str]) -> np.ndarray:
    """(n, len(types)) one-hot of each row's type among ``types``; (n, 0) for one type or none.

    Raises:
        ValueError: A row of a type not in ``types``.
    """
    if len(types) <= 1:
        return np.zeros((len(row_types), 0))
    index = {t: i for i, t in enumerate(types)}
    out = np.zeros((len(row_types), len(types)))
    for r, t in enumerate(row_types):
        if t not in index:
            raise ValueError(f"fastener type {t!r} is not one of {', '.join(types)}")
        out[r, index[t]] = 1.0
    return out


class FastenerTypesMixin:
    """``Workspace`` methods for its fastener types (needs ``settings``, ``root``, ``store``,
    ``_save_settings`` and ``_lock``)."""

    settings: Any
    root: Path
    store: Any
    _lock: Any

    def _save_settings(self, settings: Any) -> None:  # pragma: no cover - Workspace's
        raise NotImplementedError

    @property
    def template_dir(self) -> str | None:
        """The default type's template directory (absolute), None for the shipped one."""
        return self._abs(self.settings.template)

    @property
    def template_changed(self) -> bool:
        """True when the default template's files differ from those the workspace was made with."""
        fp = self.settings.template_fingerprint
        return fp is not None and fp != template_fingerprint(self.template_dir)

    @property
    def template(self) -> Template:
        """The default fastener type's template, loaded on first use."""
        return self.template_for(None)

    def _fastener_type(self) -> str:
        """The default fastener type (recorded on scans imported without one)."""
        return self.type_templates.default

    def _abs(self, d: str | None) -> str | None:
        if d is None:
            return None
        p = Path(d)
        return str(p if p.is_absolute() else self.root / p)

    @property
    def type_templates(self) -> TypeTemplates:
        """Type -> template of this workspace (the default type: ``template``'s name)."""
        with self._lock:
            tt = getattr(self, "_type_templates", None)
            key = (self.settings.template, tuple(sorted((self.settings.templates or {}).items())))
            if tt is None or getattr(self, "_type_templates_key", None) != key:
                from cpd_viewer.template import load_template

                default_dir = self._abs(self.settings.template)
                default = load_template(default_dir).name
                dirs = {t: self._abs(d) for t, d in (self.settings.templates or {}).items()}
                if default in dirs and dirs[default] != default_dir:
                    raise WorkspaceError(
                        f"{self.root}: fastener type {default!r} is the default template's name; "
                        "give its template as the workspace's template, not as a TYPE=DIR pair"
                    )
                dirs[default] = default_dir
                tt = TypeTemplates(dirs, default)
                self._type_templates, self._type_templates_key = tt, key
            return tt

    @property
    def fastener_types(self) -> tuple[str, ...]:
        """The workspace's fastener types, the default first."""
        return self.type_templates.types

    def template_for(self, fastener_type: str | None) -> Template:
        """The template of a fastener type (None: the default type's).

        Raises:
            WorkspaceError: A type with no template.
        """
        return self.type_templates.template(fastener_type)

    def template_of(self, scan_id: int) -> Template:
        """The template of a scan's fastener type.

        Raises:
            WorkspaceError: No such scan, or its type has no template.
        """
        s = self.store.get_scan(scan_id)
        if s is None:
            raise WorkspaceError(f"{self.root}: no scan with id {scan_id}")
        return self.template_for(s.fastener_type)

    def _with_types(self, ta: TrainingArrays) -> TrainingArrays:
        """``ta`` with the type indicator columns appended (unchanged with one type)."""
        types = self.fastener_types
        if len(types) <= 1:
            return ta
        ind = self.type_columns(ta.scan_ids)
        return replace(ta, X=np.hstack([np.asarray(ta.X, np.float64), ind]).astype(ta.X.dtype))

    def type_columns(self, scan_ids: Sequence[int] | np.ndarray) -> np.ndarray:
        """(n, T) one-hot fastener type of the scans (T = 0 with one type): the pooled model's
        type indicator (``workspace.types.type_indicator``), appended to its features."""
        tt = self.type_templates
        rows = [
            tt.key(s.fastener_type) if (s := self.store.get_scan(int(i))) is not None else tt.default for i in scan_ids
        ]
        return type_indicator(rows, tt.types)

    def add_template(self, fastener_type: str, template_dir: str | os.PathLike[str]) -> Template:
        """Map ``fastener_type`` to a template directory (stored absolute; loaded now to check it).
        Mapping the default type replaces the workspace's ``template``.

        Raises:
            TemplateError: The directory is not a template. WorkspaceError: An empty type name.
        """
        from cpd_viewer.template import load_template

        name = str(fastener_type).strip()
        if not name:
            raise WorkspaceError("a fastener type needs a name")
        d = str(Path(template_dir).resolve())
        tpl = load_template(d)
        if name == self.type_templates.default:
            self._save_settings(replace(self.settings, template=d, template_fingerprint=template_fingerprint(d)))
        else:
            self._save_settings(
                replace(
                    self.settings,
                    templates={**(self.settings.templates or {}), name: d},
                    template_fingerprints={
                        **(self.settings.template_fingerprints or {}),
                        name: template_fingerprint(d),
                    },
                )
            )
        return tpl


__all__ = [
    "TYPE_COLUMN",
    "FastenerTypesMixin",
    "TypeTemplates",
    "manifest_fastener_types",
    "parse_template_pairs",
    "templates_for_manifest",
    "type_indicator",
]
