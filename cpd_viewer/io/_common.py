"""Pieces every format module shares: the reader result, the reader complaint, header and table
parsing, byte-count checks, colour conversion, and the writers' argument checks.

Private to ``cpd_viewer.io``: nothing here is re-exported.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import IO, Any

import numpy as np
import numpy.typing as npt

INTENSITY_NAMES = ("intensity", "scalar_intensity", "intensities", "i")
"""Field names read as intensity (case-insensitive, first match wins)."""
RED, GREEN, BLUE = ("red", "r", "diffuse_red"), ("green", "g", "diffuse_green"), ("blue", "b", "diffuse_blue")
"""Field names read as the three colour channels."""
MAX_HEADER_BYTES = 1 << 20
"""A PLY/PCD header longer than this is garbage, not a header."""
MAX_HEADER_LINE = 1 << 16
"""Longest header line read at once."""


@dataclass
class Raw:
    """What a format reader returns: coordinates in file units, NaN/inf still present."""

    points: np.ndarray  # (N, 3) float64, or float32 (converted later)
    format: str
    colors: np.ndarray | None = None  # (N, 3) uint8
    intensity: np.ndarray | None = None  # (N,) float32
    organized_shape: tuple[int, int] | None = None
    meta: dict[str, Any] = field(default_factory=dict)


class FormatError(Exception):
    """A reader's complaint about the file; ``load_scan`` prefixes the path."""


# ----------------------------------------------------------------------------------------------
# writers: argument checks
# ----------------------------------------------------------------------------------------------


def as_xyz(points: npt.ArrayLike, name: str = "points") -> np.ndarray:
    """``points`` as a numeric (N, 3) array (values unchanged; NaN allowed: writers keep holes)."""
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"{name} must be numeric, got dtype {arr.dtype}")
    return arr


def as_colors(colors: npt.ArrayLike | None, n: int) -> np.ndarray | None:
    """(N, 3) uint8 from uint8 or float in [0, 1] colours (``None`` passes through)."""
    if colors is None:
        return None
    c = np.asarray(colors)
    if c.ndim != 2 or c.shape[1] not in (3, 4) or len(c) != n:
        raise ValueError(f"colors must have shape ({n}, 3), got {c.shape}")
    c = c[:, :3]
    if np.issubdtype(c.dtype, np.floating):
        c = np.clip(np.nan_to_num(c) * 255.0 + 0.5, 0, 255)
    return c.astype(np.uint8)


def as_intensity(intensity: npt.ArrayLike | None, n: int) -> np.ndarray | None:
    """(N,) float32 intensity (``None`` passes through)."""
    if intensity is None:
        return None
    i = np.asarray(intensity, dtype=np.float32).reshape(-1)
    if len(i) != n:
        raise ValueError(f"intensity must have {n} entries, got {len(i)}")
    return i


def coordinate_dtype(dtype: npt.DTypeLike) -> np.dtype:
    """The writers' coordinate type: float32 or float64, else ``ValueError``."""
    dt = np.dtype(dtype)
    if dt not in (np.dtype(np.float32), np.dtype(np.float64)):
        raise ValueError(f"dtype must be float32 or float64, got {dt}")
    return dt


# ----------------------------------------------------------------------------------------------
# readers: messages and checks
# ----------------------------------------------------------------------------------------------


def snippet(s: str | bytes, n: int = 40) -> str:
    """A short quoted excerpt of a header line or token for an error message."""
    if isinstance(s, bytes):
        s = s.decode("latin-1")
    s = s.strip()
    return repr(s if len(s) <= n else s[:n] + "...")


def lines_word(k: int) -> str:
    """``'1 data line'``, ``'3 data lines'`` (negative counts read as 0)."""
    k = max(k, 0)
    return f"{k:,} data line{'' if k == 1 else 's'}"


def check_bytes(have: int, need: int, what: str) -> None:
    """Raise ``FormatError`` when fewer than ``need`` bytes are left for ``what`` (before any read)."""
    if have < need:
        raise FormatError(f"truncated: the header promises {what} ({need:,} bytes) but only {have:,} bytes follow")


def read_header_lines(f: IO[bytes], stop: Callable[[str], bool]) -> list[str]:
    """Header lines up to and including the one ``stop`` accepts; the file is left just after it.

    Stops at end of file or after ``MAX_HEADER_BYTES`` (the caller reports the missing terminator).
    """
    lines: list[str] = []
    total = 0
    while True:
        raw = f.readline(MAX_HEADER_LINE)
        if not raw:
            return lines  # EOF: caller reports the missing terminator
        total += len(raw)
        line = raw.decode("latin-1").rstrip("\r\n")
        lines.append(line)
        if stop(line) or total > MAX_HEADER_BYTES:
            return lines


def find_name(names: list[str], wanted: tuple[str, ...]) -> str | None:
    """The first of ``wanted`` among ``names`` (case-insensitive), spelled as in ``names``."""
    lower = {n.lower(): n for n in names}
    for w in wanted:
        if w in lower:
            return lower[w]
    return None


# ----------------------------------------------------------------------------------------------
# readers: arrays
# ----------------------------------------------------------------------------------------------


def channels_to_uint8(chans: list[np.ndarray]) -> np.ndarray:
    """Three (N,) colour channels of any numeric type -> (N, 3) uint8.

    Floats in [0, 1] are scaled by 255; integers above 255 (16-bit colour) are shifted down 8 bits.
    """
    c = np.stack([np.asarray(ch) for ch in chans], axis=1)
    if c.dtype == np.uint8:
        return c
    if np.issubdtype(c.dtype, np.floating):
        c = np.nan_to_num(c.astype(np.float64))
        hi = float(c.max()) if c.size else 0.0
        if hi <= 1.0:
            c = c * 255.0 + 0.5
        return np.clip(c, 0, 255).astype(np.uint8)
    hi = int(c.max()) if c.size else 0
    if hi > 255:
        c = c.astype(np.int64) >> 8
    return np.clip(c, 0, 255).astype(np.uint8)


def xyz_from_fields(get: Callable[[str], np.ndarray], names: tuple[str, str, str], n: int) -> np.ndarray:
    """Three (N,) fields as one (N, 3) array: a new C-contiguous float64 array, or, when they are
    adjacent native float32 fields of one record array (the usual ``x y z`` at the start of a
    PLY/PCD record), a read-only strided float32 view of it (``load_scan`` converts it to float64
    in its one pass over the points).
    """
    cols = [get(name) for name in names]
    a = cols[0]
    base = a.base if a.base is not None else None
    if (
        base is not None
        and all(c.base is base and c.dtype == a.dtype and c.strides == a.strides for c in cols)
        and a.ndim == 1
        and cols[1].__array_interface__["data"][0] - a.__array_interface__["data"][0] == a.itemsize
        and cols[2].__array_interface__["data"][0] - a.__array_interface__["data"][0] == 2 * a.itemsize
    ):
        view = np.lib.stride_tricks.as_strided(a, shape=(n, 3), strides=(a.strides[0], a.itemsize), writeable=False)
        return view if view.dtype == np.float32 and view.flags.aligned else view.astype(np.float64)
    out = np.empty((n, 3), dtype=np.float64)
    for k, c in enumerate(cols):
        out[:, k] = c
    return out


def parse_table(
    rows: list[str],
    linenos: list[int],
    ncols: int,
    *,
    what: str = "line",
) -> np.ndarray:
    """Whitespace-separated numeric rows -> (len(rows), ncols) float64.

    Args:
        rows: The data lines (comments and blank lines removed; commas already turned to spaces).
        linenos: 1-based file line number of each row (for the error message).
        ncols: Values each row must have.
        what: Word used in messages.

    Returns:
        The (len(rows), ncols) float64 table.

    Raises:
        FormatError: Naming the first line with a wrong value count or a token that is not a number.
    """
    tokens = " ".join(rows).split()
    if len(tokens) == len(rows) * ncols:
        try:
            return np.array(tokens, dtype=np.float64).reshape(len(rows), ncols)
        except ValueError:
            pass
    # slow path: find the culprit
    for row, ln in zip(rows, linenos, strict=True):
        toks = row.split()
        if len(toks) != ncols:
            raise FormatError(f"{what} {ln}: expected {ncols} values, found {len(toks)} ({snippet(row)})")
        for t in toks:
            try:
                float(t)
            except ValueError:
                raise FormatError(f"{what} {ln}: {snippet(t)} is not a number") from None
    raise FormatError("cannot parse the numeric data")  # pragma: no cover - the loop above finds it


def data_lines(text: str, first_lineno: int, *, comments: bool) -> tuple[list[str], list[int]]:
    """Non-blank lines of ``text`` (with ``#`` comments stripped when ``comments``) and their line numbers."""
    lines = text.splitlines()
    rows: list[str] = []
    nos: list[int] = []
    strip_comments = comments and "#" in text
    for i, line in enumerate(lines):
        if strip_comments:
            line = line.split("#", 1)[0]
        if line.strip():
            rows.append(line)
            nos.append(first_lineno + i)
    return rows, nos
