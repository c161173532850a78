"""Options the commands share, derived from the config dataclasses (``cpd_viewer.config``).

- :func:`add_pipeline_options`: ``--config FILE``, ``--set SECTION.FIELD=VALUE`` and the
  ``--k`` / ``--p`` shortcuts of the pipeline config;
- :func:`add_set_option`: a ``--set``-style option for another config (the synthetic scanner's);
- :func:`add_config_help`: ``--help-config``, every ``section.field`` with its type, default,
  range and docstring;
- :func:`pipeline_config_from_args`: the effective ``PipelineConfig``.

Nothing is declared twice: values are converted and checked by ``cpd_viewer.config.override``
(one-line errors naming the option), help comes from the fields' docstrings and range metadata,
read only when help is printed (``--help`` stays fast: this module imports the stdlib-only
config module, nothing heavy).
"""

from __future__ import annotations

import argparse
import sys
import textwrap
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from cpd_viewer.config import (
    PipelineConfig,
    config_fields,
    field_spec,
    load_config_file,
    override,
)

PIPELINE_SHORTCUTS: tuple[tuple[str, str], ...] = (("--k", "normals.k"), ("--p", "features.p"))
"""Short options for the two parameters of the paper (flag, config field)."""


@dataclass(frozen=True)
class ConfigSection:
    """A config root the command's options override, as ``--help-config`` lists it.

    Attributes:
        title: Heading in ``--help-config``.
        option: The option that sets its fields (``--set``, ``--synth-set``).
        root: Returns the root (a config dataclass type or a mapping of section names to them);
            called only when help is printed, so a heavy import may wait inside it.
    """

    title: str
    option: str
    root: Callable[[], Any]


def _synth_root() -> dict[str, Any]:
    from cpd_viewer.synth.config import FastenerConfig, ScannerConfig

    return {"scanner": ScannerConfig, "fastener": FastenerConfig}


PIPELINE = ConfigSection("pipeline config (cpd_viewer/config.py)", "--set", lambda: PipelineConfig)


def synth_section(option: str) -> ConfigSection:
    """The synthetic scanner's configs (``scanner.*``, ``fastener.*``) set by ``option``."""
    return ConfigSection("synthetic scanner config (cpd_viewer/synth/config.py)", option, _synth_root)


def _escape(text: str) -> str:
    return text.replace("%", "%%")  # argparse %-formats help strings


class _FieldOption(argparse.Action):
    """An option that sets one config field (``--k`` -> ``normals.k``); stores the text given.

    The value is converted and checked later by ``override`` (one-line error naming the option);
    the help (the field's docstring, type, range, default) is built only when help is printed.
    """

    def __init__(
        self, option_strings: Sequence[str], dest: str, *, section: ConfigSection, path: str, **kwargs: Any
    ) -> None:
        self.section, self.path = section, path
        super().__init__(option_strings, dest, **kwargs)

    @property
    def help(self) -> str:
        spec = field_spec(self.section.root(), self.path)
        return _escape(f"{self.path} ({spec.describe()}): {spec.doc}")

    @help.setter
    def help(self, value: str | None) -> None:  # pyright: ignore[reportIncompatibleVariableOverride]
        pass  # argparse assigns it in __init__; ours is derived

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: Any,
        option_string: str | None = None,
    ) -> None:
        setattr(namespace, self.dest, values)


def format_config_help(sections: Sequence[ConfigSection], width: int = 100) -> str:
    """Every field of each section: ``section.field: type, range, default`` and its docstring."""
    lines: list[str] = []
    for s in sections:
        lines.append(f"{s.title}, set with {s.option} SECTION.FIELD=VALUE:")
        for spec in config_fields(s.root()):
            lines.append(f"  {spec.name}: {spec.describe()}")
            if spec.doc:
                lines.extend(textwrap.wrap(spec.doc, width, initial_indent=" " * 6, subsequent_indent=" " * 6))
        lines.append("")
    lines.append(
        "Values: numbers as typed, none for an optional field, tuples as 1,2,3; ranges are inclusive "
        "unless written (a, b] or > a."
    )
    return "\n".join(lines) + "\n"


class _ConfigHelp(argparse.Action):
    def __init__(
        self,
        option_strings: Sequence[str],
        dest: str = argparse.SUPPRESS,
        *,
        sections: Sequence[ConfigSection],
        **kwargs: Any,
    ) -> None:
        self.sections = tuple(sections)
        super().__init__(option_strings, dest, default=argparse.SUPPRESS, nargs=0, **kwargs)

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: Any,
        option_string: str | None = None,
    ) -> None:
        sys.stdout.write(format_config_help(self.sections))
        parser.exit()


def add_config_help(parser: argparse.ArgumentParser, sections: Sequence[ConfigSection]) -> None:
    """``--help-config``: print every field of ``sections`` (type, default, range, doc) and exit."""
    parser.add_argument(
        "--help-config",
        action=_ConfigHelp,
        sections=sections,
        help="list every config field (SECTION.FIELD, type, default, range, description) and exit",
    )


def add_set_option(parser: argparse.ArgumentParser, section: ConfigSection, example: str) -> None:
    """A repeatable ``section.option SECTION.FIELD=VALUE`` override option."""
    parser.add_argument(
        section.option,
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        dest=section.option.lstrip("-").replace("-", "_"),
        help=f"override a config field, e.g. {section.option} {example} (repeatable; --help-config lists the fields)",
    )


def add_pipeline_options(
    parser: argparse.ArgumentParser, *, shortcuts: bool = True, extra_sections: Sequence[ConfigSection] = ()
) -> None:
    """``--config``, ``--set``, ``--k``/``--p`` (unless ``shortcuts`` is False) and ``--help-config``.

    Args:
        parser: The subcommand's parser.
        shortcuts: Add ``PIPELINE_SHORTCUTS`` (a command with its own ``--k`` leaves them out).
        extra_sections: More configs for ``--help-config`` (their options are added by the caller).
    """
    parser.add_argument(
        "--config", metavar="FILE", help="pipeline config JSON (as written beside outputs, or a workspace.json)"
    )
    add_set_option(parser, PIPELINE, "plane.threshold_mm=0.2")
    if shortcuts:
        for flag, path in PIPELINE_SHORTCUTS:
            parser.add_argument(
                flag,
                action=_FieldOption,
                section=PIPELINE,
                path=path,
                dest=path,
                metavar=path.rpartition(".")[2].upper(),
            )
    add_config_help(parser, (PIPELINE, *extra_sections))


def field_values(text: str, flag: str, path: str, *, allow_empty: bool = False) -> list[Any]:
    """The comma-separated values of ``flag`` (a grid such as ``--k 6,16,32``), each converted and
    checked as the pipeline field ``path`` (its type and range).

    Raises:
        ValueError: ``<flag> <text>: <problem>`` on one line; also an empty list unless ``allow_empty``.
    """
    spec = field_spec(PipelineConfig, path)
    values = [x for x in text.split(",") if x.strip()]
    if not values and not allow_empty:
        raise ValueError(f"{flag} is empty")
    try:
        return [spec.coerce(x) for x in values]
    except ValueError as err:
        raise ValueError(f"{flag} {text}: {err}") from None


def pipeline_config_from_args(args: argparse.Namespace) -> PipelineConfig:
    """The effective ``PipelineConfig``: ``--config``, then ``--set``, then ``--k`` and ``--p``.

    Raises:
        ValueError: A bad file, assignment or value (one line naming the option).
    """
    cfg = load_config_file(args.config) if getattr(args, "config", None) else PipelineConfig()
    cfg = override(cfg, list(getattr(args, "set", None) or []), option="--set")
    for flag, path in PIPELINE_SHORTCUTS:
        value = getattr(args, path, None)
        if value is not None:
            cfg = override(cfg, [f"{path}={value}"], option=flag)
    return cfg
