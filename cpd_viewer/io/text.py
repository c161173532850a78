"""XYZ / TXT / CSV: one point per line, optional header naming the columns, ``#`` comments.

Separators: whitespace, ``,`` or ``;`` (decided from the first data line). Without a header the
first three columns are x y z and the rest are ignored (counted in ``meta``); with one, ``x y z``
may be in any order and colour and intensity columns are read by name. A CloudCompare ``//X,Y,Z``
header is accepted.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from cpd_viewer.io._common import (
    BLUE,
    GREEN,
    INTENSITY_NAMES,
    RED,
    FormatError,
    Raw,
    channels_to_uint8,
    data_lines,
    find_name,
    parse_table,
)

__all__ = ["read_text"]


def _is_number(tok: str) -> bool:
    try:
        float(tok)
        return True
    except ValueError:
        return False


def read_text(path: Path) -> Raw:
    """Read a text point file (``.xyz``, ``.txt``, ``.csv``).

    Args:
        path: The file.

    Returns:
        ``Raw`` with the (N, 3) file-unit points, and colour/intensity when a header names them.

    Raises:
        FormatError: Binary data, no data lines, fewer than 3 columns, a header without x/y/z or
            of another width than the data, a ragged line or a token that is not a number.
    """
    blob = path.read_bytes()
    if b"\x00" in blob[:4096]:
        raise FormatError("binary data in a text point file")
    text = blob.decode("utf-8", errors="replace")
    rows, nos = data_lines(text, 1, comments=True)
    if not rows:
        raise FormatError("no points (the file has no data lines)")
    first = rows[0].strip()
    if first.startswith("//"):  # CloudCompare: //X,Y,Z,R,G,B
        first = first[2:]
    sep = "," if "," in first else (";" if ";" in first else None)

    def split(line: str) -> list[str]:
        return [t.strip() for t in line.split(sep)] if sep else line.split()

    toks = split(first)
    header: list[str] | None = None
    header_line = 0
    if not all(_is_number(t) for t in toks):
        header = [t.strip("\"'").lower() for t in toks]
        header_line = nos[0]
        rows, nos = rows[1:], nos[1:]
        if not rows:
            raise FormatError("no points (only a header line)")
    ncols = len(split(rows[0]))
    if header is not None and len(header) != ncols:
        raise FormatError(
            f"the header (line {header_line}) names {len(header)} columns but line {nos[0]} has {ncols} values"
        )
    if ncols < 3:
        raise FormatError(f"line {nos[0]}: expected at least 3 values (x y z), found {ncols}")
    if sep is not None:
        rows = [r.replace(sep, " ") for r in rows]
    table = parse_table(rows, nos, ncols)
    meta: dict[str, Any] = {"columns": header, "delimiter": sep or "whitespace"}
    fmt = {".csv": "csv", ".txt": "txt", ".xyz": "xyz"}.get(path.suffix.lower(), "text")
    if header is None:
        if ncols > 3:
            meta["ignored_columns"] = ncols - 3  # without a header the extra columns' meaning is unknown
        return Raw(table[:, :3], fmt, meta=meta)
    idx = {name: k for k, name in reversed(list(enumerate(header)))}
    if not all(c in idx for c in "xyz"):
        raise FormatError(f"the header (line {header_line}) has no x/y/z columns: {', '.join(header)}")
    pts = table[:, [idx["x"], idx["y"], idx["z"]]]
    rgb = [find_name(header, c) for c in (RED, GREEN, BLUE)]
    colors = channels_to_uint8([table[:, idx[c]] for c in rgb]) if None not in rgb else None  # type: ignore[index]
    iname = find_name(header, INTENSITY_NAMES)
    intensity = table[:, idx[iname]].astype(np.float32) if iname else None
    return Raw(pts, fmt, colors=colors, intensity=intensity, meta=meta)
