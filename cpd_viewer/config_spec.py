"""The machinery of the config dataclasses: ranges, field specs, type coercion, overrides.

Generic over frozen dataclasses (nested to any depth) and mappings of section names to them, so
the pipeline config (:mod:`cpd_viewer.config`) and the synthetic scanner's configs share it.
:mod:`cpd_viewer.config` re-exports every public name; import them from there.

- :class:`Range`: the interval a numeric field must lie in, attached as field metadata
  (``k: int = field(default=16, metadata={"range": Range(ge=3, le=64)})``), checked by
  :func:`check_fields` from ``__post_init__``;
- :func:`field_spec` / :func:`config_fields`: type, default, bounds, ``Literal`` choices and the
  field's docstring (the string literal after it, read from the source on first use) for the CLI
  and the GUI;
- :func:`coerce`: CLI text or a JSON value to a field's declared type;
- :func:`override`: ``SECTION.FIELD=VALUE`` assignments or a nested dict applied to a config,
  with one-line errors naming the option, the assignment and the known names.

Kept apart from :mod:`cpd_viewer.config`, whose source is part of the feature caches' code
fingerprint: help text and parsing here cannot change a feature (the config values can, and
they are in ``config_hash``).
"""

from __future__ import annotations

import ast
import functools
import inspect
import itertools
import math
import textwrap
import types
import typing
from collections.abc import Iterable, Mapping
from dataclasses import MISSING, Field, dataclass, fields, is_dataclass, replace
from typing import Any, Literal, TypeVar

from cpd_viewer.errors import one_line

__all__ = ["FieldSpec", "Range", "check_fields", "coerce", "config_fields", "field_spec", "override", "type_name"]

C = TypeVar("C")


def _num(v: float) -> str:
    return str(int(v)) if float(v).is_integer() else repr(v)


@dataclass(frozen=True)
class Range:
    """The interval a numeric config field must lie in (at most one lower and one upper bound).

    Args:
        ge: Inclusive lower bound (``value >= ge``).
        gt: Exclusive lower bound (``value > gt``).
        le: Inclusive upper bound (``value <= le``).
        lt: Exclusive upper bound (``value < lt``).
    """

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None

    def __post_init__(self) -> None:
        if self.ge is not None and self.gt is not None or self.le is not None and self.lt is not None:
            raise ValueError("a Range takes at most one lower bound (ge or gt) and one upper bound (le or lt)")

    @property
    def min(self) -> float | None:
        """The lower bound (inclusive or not), or None."""
        return self.ge if self.ge is not None else self.gt

    @property
    def max(self) -> float | None:
        """The upper bound (inclusive or not), or None."""
        return self.le if self.le is not None else self.lt

    def contains(self, value: Any) -> bool:
        """Whether ``value`` lies in the range (NaN never does).

        Raises:
            TypeError: ``value`` does not compare with numbers.
        """
        return (
            (self.ge is None or value >= self.ge)
            and (self.gt is None or value > self.gt)
            and (self.le is None or value <= self.le)
            and (self.lt is None or value < self.lt)
        )

    def __str__(self) -> str:
        lo, hi = self.min, self.max
        if lo is not None and hi is not None:
            if self.ge is not None and self.le is not None:
                return f"{_num(lo)}..{_num(hi)}"
            return f"{'[' if self.ge is not None else '('}{_num(lo)}, {_num(hi)}{']' if self.le is not None else ')'}"
        if lo is not None:
            return f"{'>=' if self.ge is not None else '>'} {_num(lo)}"
        if hi is not None:
            return f"{'<=' if self.le is not None else '<'} {_num(hi)}"
        return "any value"

    def check(self, name: str, value: Any) -> None:
        """Raise a one-line ``ValueError`` naming ``name`` unless ``value`` lies in the range."""
        try:
            ok = self.contains(value)
        except TypeError:
            raise ValueError(f"{name} must be a number, got {value!r}") from None
        if not ok:
            two_sided = self.min is not None and self.max is not None
            raise ValueError(f"{name} must be {'in ' if two_sided else ''}{self}, got {value}")


# --- field types, docstrings and ranges -------------------------------------------------------

_NONE_WORDS = ("none", "null", "")
_BOOL_WORDS = {"true": True, "yes": True, "on": True, "1": True, "false": False, "no": False, "off": False, "0": False}


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    """The resolved annotations of a dataclass (``from __future__ import annotations`` makes them text)."""
    return typing.get_type_hints(cls)


@functools.cache
def _fields(cls: type) -> dict[str, Field[Any]]:
    return {f.name: f for f in fields(cls) if f.init}


@functools.cache
def _field_docs(cls: type) -> dict[str, str]:
    """Each field's docstring (the string literal after it), on one line; read from the source once."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError, SyntaxError):  # no source (frozen app, interactive class)
            continue
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for stmt, nxt in itertools.pairwise(body):
            if (
                isinstance(stmt, ast.AnnAssign)
                and isinstance(stmt.target, ast.Name)
                and isinstance(nxt, ast.Expr)
                and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)
            ):
                docs[stmt.target.id] = " ".join(nxt.value.value.split())
    return docs


def _is_union(tp: Any) -> bool:
    return typing.get_origin(tp) in (typing.Union, types.UnionType)


def _optional(tp: Any) -> bool:
    return _is_union(tp) and type(None) in typing.get_args(tp)


def _choices(tp: Any) -> tuple[Any, ...] | None:
    if typing.get_origin(tp) is Literal:
        return typing.get_args(tp)
    if _is_union(tp):
        for arg in typing.get_args(tp):
            if typing.get_origin(arg) is Literal:
                return typing.get_args(arg)
    return None


def _is_section(tp: Any) -> bool:
    return isinstance(tp, type) and is_dataclass(tp)


def type_name(tp: Any) -> str:
    """A short readable name of a field type: ``int``, ``float | None``, ``'camera' | 'propagate'``."""
    origin = typing.get_origin(tp)
    if origin is Literal:
        return " | ".join(repr(a) for a in typing.get_args(tp))
    if _is_union(tp):
        return " | ".join(type_name(a) for a in typing.get_args(tp))
    if origin is tuple:
        return "tuple[" + ", ".join("..." if a is Ellipsis else type_name(a) for a in typing.get_args(tp)) + "]"
    if tp is type(None):
        return "None"
    if isinstance(tp, type):
        return tp.__name__
    return str(tp).replace("typing.", "")


def _expected(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if _is_union(tp):
        inner = [a for a in typing.get_args(tp) if a is not type(None)]
        text = " or ".join(_expected(a) for a in inner)
        return f"{text} or none" if _optional(tp) else text
    if origin is tuple:
        args = typing.get_args(tp)
        count = "" if len(args) == 2 and args[1] is Ellipsis else f"{len(args)} "
        return f"{count}comma-separated values ({type_name(tp)})"
    return {int: "an integer", float: "a finite number", bool: "true or false", str: "text"}.get(tp, type_name(tp))


def _bad(tp: Any, value: Any) -> ValueError:
    return ValueError(f"expected {_expected(tp)}, got {value!r}")


def _number(value: Any) -> float | None:
    if isinstance(value, bool):
        return None
    if isinstance(value, (int, float)):
        return float(value)
    if isinstance(value, str):
        try:
            return float(value.strip())
        except ValueError:
            return None
    return None


def coerce(tp: Any, value: Any) -> Any:
    """``value`` converted to the declared field type ``tp``.

    ``value`` is CLI text (``"16"``, ``"none"``, ``"1,2,3"``, ``"(1, 2, 3)"``, ``"true"``) or a JSON
    value (number, list, null, bool). Handled: ``int``, ``float``, ``bool``, ``str``,
    ``Literal[...]``, ``X | None`` and ``tuple[...]`` (fixed length or ``tuple[X, ...]``). A boolean
    is never a number, an ``int`` field takes integral values only, a ``float`` must be finite, a
    list becomes a tuple; other annotations pass the value through.

    Raises:
        ValueError: ``expected <what>, got <value>`` (one line).
    """
    origin = typing.get_origin(tp)
    text = value.strip() if isinstance(value, str) else None
    if origin is Literal:
        for choice in typing.get_args(tp):
            given = text if text is not None and isinstance(choice, str) else value
            if given == choice or (text is not None and not isinstance(choice, str) and text == str(choice)):
                return choice
        raise _bad(tp, value)
    if _is_union(tp):
        if _optional(tp) and (value is None or (text is not None and text.lower() in _NONE_WORDS)):
            return None
        for arg in typing.get_args(tp):
            if arg is not type(None):
                try:
                    return coerce(arg, value)
                except ValueError:
                    pass
        raise _bad(tp, value)
    if tp is bool:
        if isinstance(value, bool):
            return value
        if text is not None and text.lower() in _BOOL_WORDS:
            return _BOOL_WORDS[text.lower()]
        raise _bad(tp, value)
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        number = _number(value)
        if number is None or not math.isfinite(number) or not number.is_integer():
            raise _bad(tp, value)
        try:
            return int(text) if text is not None else int(number)  # int(text) stays exact beyond 2**53
        except ValueError:
            return int(number)  # "1e3"
    if tp is float:
        number = _number(value)
        if number is None or not math.isfinite(number):
            raise _bad(tp, value)
        return number
    if tp is str:
        if text is None:
            raise _bad(tp, value)
        return value
    if origin is tuple or tp is tuple:
        return _coerce_tuple(tp, value, text)
    return value


def _coerce_tuple(tp: Any, value: Any, text: str | None) -> tuple[Any, ...]:
    if text is not None:
        inner = text[1:-1] if text[:1] + text[-1:] in ("()", "[]") else text
        items: list[Any] = [] if not inner.strip() else [p.strip() for p in inner.split(",")]
    elif isinstance(value, (list, tuple)):
        items = list(value)
    else:
        raise _bad(tp, value)
    args = typing.get_args(tp)
    if not args:
        return tuple(items)
    if len(args) == 2 and args[1] is Ellipsis:
        kinds = [args[0]] * len(items)
    elif len(items) != len(args):
        raise _bad(tp, value)
    else:
        kinds = list(args)
    try:
        return tuple(coerce(k, v) for k, v in zip(kinds, items, strict=True))
    except ValueError:
        raise _bad(tp, value) from None


@functools.cache
def _rules(cls: type) -> tuple[tuple[str, Range | None, tuple[Any, ...] | None, bool], ...]:
    hints = _hints(cls)
    out = []
    for f in fields(cls):
        tp = hints.get(f.name, Any)
        rng, choices = f.metadata.get("range"), _choices(tp)
        if rng is not None or choices is not None:
            out.append((f.name, rng, choices, _optional(tp)))
    return tuple(out)


def check_fields(cfg: Any) -> None:
    """Check each field of the config dataclass ``cfg`` against its declared range and choices.

    Every config's ``__post_init__`` calls it; a ``None`` passes where the type allows it.

    Raises:
        ValueError: One line naming the field, what it must be and the value.
    """
    cls: Any = type(cfg)
    for name, rng, choices, optional in _rules(cls):
        value = getattr(cfg, name)
        if value is None and optional:
            continue
        if choices is not None and value not in choices:
            raise ValueError(f"{name} must be one of {', '.join(map(repr, choices))}, got {value!r}")
        if rng is not None:
            rng.check(name, value)


@dataclass(frozen=True)
class FieldSpec:
    """What one config field accepts, for the CLI and the GUI (``field_spec(PipelineConfig, "normals.k")``).

    Attributes:
        name: Dotted path from the root (``"normals.k"``).
        type: The declared type, resolved (``int``, ``float | None``, ``Literal['camera', 'propagate']``).
        default: The field's value in the root: the default config when the root is a type.
        min: Lower bound (exclusive when ``min_exclusive``), or None.
        max: Upper bound (exclusive when ``max_exclusive``), or None.
        choices: The values a ``Literal`` field allows, or None.
        doc: The field's docstring on one line ("" when the source is not available).
        min_exclusive: The value must be strictly above ``min``.
        max_exclusive: The value must be strictly below ``max``.
    """

    name: str
    type: Any
    default: Any
    min: float | None
    max: float | None
    choices: tuple[Any, ...] | None
    doc: str
    min_exclusive: bool = False
    max_exclusive: bool = False

    @property
    def range(self) -> Range | None:
        """The bounds as a :class:`Range` (what ``__post_init__`` checks), or None."""
        if self.min is None and self.max is None:
            return None
        lo = {"gt" if self.min_exclusive else "ge": self.min} if self.min is not None else {}
        hi = {"lt" if self.max_exclusive else "le": self.max} if self.max is not None else {}
        return Range(**lo, **hi)

    @property
    def optional(self) -> bool:
        """Whether None is allowed."""
        return _optional(self.type)

    @property
    def type_name(self) -> str:
        """The type, readable: ``int``, ``float | None``, ``'camera' | 'propagate'``."""
        return type_name(self.type)

    def describe(self) -> str:
        """``int, 3..64, default 16``: the type, the range (if any) and the default."""
        rng = self.range
        return f"{self.type_name}{f', {rng}' if rng else ''}, default {self.default!r}"

    def check(self, value: Any) -> None:
        """Raise a one-line ``ValueError`` naming the field unless ``value`` is an allowed value."""
        if value is None and self.optional:
            return
        if self.choices is not None and value not in self.choices:
            raise ValueError(f"{self.name} must be one of {', '.join(map(repr, self.choices))}, got {value!r}")
        rng = self.range
        if rng is not None:
            rng.check(self.name, value)

    def coerce(self, value: Any) -> Any:
        """``value`` (text or JSON) converted to the field's type and checked (see :func:`coerce`).

        Raises:
            ValueError: ``<name>: expected ...`` or ``<name> must be ...`` (one line).
        """
        try:
            converted = coerce(self.type, value)
        except ValueError as err:
            raise ValueError(f"{self.name}: {err}") from None
        self.check(converted)
        return converted


def _default_of(f: Field[Any]) -> Any:
    if f.default is not MISSING:
        return f.default
    if f.default_factory is not MISSING:
        return f.default_factory()
    return MISSING


def _known(names: Iterable[str]) -> str:
    return ", ".join(names)


def field_spec(cfg: Any, path: str) -> FieldSpec:
    """The spec of one leaf field of a config.

    Args:
        cfg: A config dataclass type (``PipelineConfig``) or instance, or a mapping of section
            names to either (``{"scanner": ScannerConfig, "fastener": FastenerConfig}``).
        path: Dotted field path, e.g. ``"normals.k"``.

    Returns:
        Name, type, default (the instance's value, or the default config's), bounds from the
        field's ``Range`` metadata, ``Literal`` choices and the field's docstring.

    Raises:
        ValueError: ``path`` names no leaf field (one line, listing the known names).
    """
    node: Any = cfg
    parts = path.split(".")
    for i, part in enumerate(parts):
        here = ".".join(parts[:i])
        if isinstance(node, Mapping):
            if part not in node:
                raise ValueError(f"{path}: unknown section {part!r}; known: {_known(node)}")
            node = node[part]
            continue
        cls = node if isinstance(node, type) else type(node)
        if not is_dataclass(cls):
            raise ValueError(f"{path}: {here} is a value, not a section")
        if part not in _fields(cls):
            raise ValueError(f"{path}: {here or cls.__name__} has no field {part!r}; known: {_known(_fields(cls))}")
        f, tp = _fields(cls)[part], _hints(cls)[part]
        value = _default_of(f) if isinstance(node, type) else getattr(node, part)
        if i < len(parts) - 1:
            node = value if is_dataclass(value) else tp
            continue
        if _is_section(tp):
            raise ValueError(f"{path} is a section; its fields are {path}.{{{_known(_fields(tp))}}}")
        rng: Range | None = f.metadata.get("range")
        return FieldSpec(
            name=path,
            type=tp,
            default=None if value is MISSING else value,
            min=rng.min if rng else None,
            max=rng.max if rng else None,
            choices=_choices(tp),
            doc=_field_docs(cls).get(part, ""),
            min_exclusive=bool(rng and rng.gt is not None),
            max_exclusive=bool(rng and rng.lt is not None),
        )
    raise ValueError(f"{path}: a section, not a field")


def config_fields(cfg: Any) -> tuple[FieldSpec, ...]:
    """Every leaf field of ``cfg`` (as :func:`field_spec` takes it), in declaration order."""
    out: list[FieldSpec] = []

    def walk(node: Any, prefix: str) -> None:
        if isinstance(node, Mapping):
            for key, sub in node.items():
                walk(sub, f"{prefix}{key}.")
            return
        cls = node if isinstance(node, type) else type(node)
        for name, f in _fields(cls).items():
            value = _default_of(f) if isinstance(node, type) else getattr(node, name)
            if is_dataclass(value) or _is_section(_hints(cls)[name]):
                walk(value if is_dataclass(value) else _hints(cls)[name], f"{prefix}{name}.")
            else:
                out.append(field_spec(cfg, prefix + name))

    walk(cfg, "")
    return tuple(out)


# --- overrides: the one parser of --set, --synth-set, config files and workspace.json ------------


@dataclass(frozen=True)
class _Item:
    path: tuple[str, ...]
    value: Any
    label: str


def _items(changes: Iterable[str] | Mapping[str, Any], option: str) -> list[_Item]:
    if isinstance(changes, Mapping):
        out: list[_Item] = []

        def flatten(data: Mapping[str, Any], prefix: tuple[str, ...]) -> None:
            for key, value in data.items():
                path = (*prefix, str(key))
                if isinstance(value, Mapping):
                    flatten(value, path)
                else:
                    out.append(_Item(path, value, f"{option}: {'.'.join(path)}"))

        flatten(changes, ())
        return out
    if isinstance(changes, str):
        raise TypeError("override() takes a list of 'SECTION.FIELD=VALUE' strings or a dict, not one string")
    items = []
    for item in changes:
        key, sep, value = item.partition("=")
        path = tuple(p.strip() for p in key.split("."))
        if not sep or not all(path):
            raise ValueError(f"{option} {item!r}: expected SECTION.FIELD=VALUE")
        items.append(_Item(path, value.strip(), f"{option} {item}"))
    return items


def _apply(node: Any, items: list[_Item], depth: int) -> Any:
    groups: dict[str, list[_Item]] = {}
    for it in items:
        groups.setdefault(it.path[depth], []).append(it)
    here = ".".join(items[0].path[:depth])
    if isinstance(node, Mapping):
        out = dict(node)
        for key, group in groups.items():
            if key not in node:
                raise ValueError(f"{group[0].label}: unknown section {key!r}; known: {_known(node)}")
            leaf = [it for it in group if len(it.path) == depth + 1]
            if leaf:
                raise ValueError(f"{leaf[0].label}: {key} is a section; set {key}.FIELD=VALUE")
            out[key] = _apply(node[key], group, depth + 1)
        return out
    if not is_dataclass(node) or isinstance(node, type):
        raise ValueError(f"{items[0].label}: {here or type(node).__name__} is a value, not a section")
    cls: Any = type(node)
    flds, changes = _fields(cls), {}
    for key, group in groups.items():
        name = ".".join((*items[0].path[:depth], key))
        if key not in flds:
            what = (
                f"{here} has no field"
                if here
                else f"unknown {'section' if len(group[0].path) > depth + 1 else 'field'}"
            )
            raise ValueError(f"{group[0].label}: {what} {key!r}; known: {_known(flds)}")
        current = getattr(node, key)
        if is_dataclass(current):
            leaf = [it for it in group if len(it.path) == depth + 1]
            if leaf:
                sub_cls: Any = type(current)
                raise ValueError(f"{leaf[0].label}: {name} is a section; its fields are {_known(_fields(sub_cls))}")
            changes[key] = _apply(current, group, depth + 1)
            continue
        rng: Range | None = flds[key].metadata.get("range")
        for it in group:  # a field given twice keeps the last value
            if len(it.path) > depth + 1:
                raise ValueError(f"{it.label}: {name} is a value, not a section")
            try:
                value = coerce(_hints(cls)[key], it.value)
                if rng is not None and value is not None:
                    rng.check(name, value)
            except ValueError as err:
                raise ValueError(f"{it.label}: {err}") from None
            changes[key] = value
    try:
        return replace(node, **changes)
    except (ValueError, TypeError) as err:  # a rule between fields (__post_init__)
        labels = "; ".join(dict.fromkeys(it.label for it in items))
        raise ValueError(f"{labels}: {one_line(err)}") from None


def override(root: C, changes: Iterable[str] | Mapping[str, Any], *, option: str = "--set") -> C:
    """A copy of ``root`` with field assignments applied: the one override parser.

    Args:
        root: A frozen config dataclass (nested to any depth, e.g. ``PipelineConfig()``) or a
            mapping of section names to configs (``{"scanner": ScannerConfig(), "fastener":
            FastenerConfig()}``; a dict with the same keys comes back).
        changes: ``["normals.k=20", "plane.threshold_mm=0.2"]`` (text converted by each field's
            declared type, see :func:`coerce`), or a nested dict of JSON values
            (``{"normals": {"k": 20}}``, as in a config file). A field given twice keeps the last.
        option: Names the source in error messages (``--set``, ``--synth-set``, a file path).

    Returns:
        The new config (``root`` itself when there is nothing to apply).

    Raises:
        ValueError: One line: the option and assignment, then the problem (an unknown section or
            field lists the known ones; a value outside the field's range names the range).
    """
    items = _items(changes, option)
    return _apply(root, items, 0) if items else root
