"""The one JSON sanitiser: numpy scalars and arrays, paths, tuples and dataclasses to plain JSON
values; NaN and inf to ``None`` (JSON has neither). Used by every writer of JSON in the package."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, is_dataclass
from pathlib import PurePath
from typing import Any

import numpy as np


def jsonable(value: Any) -> Any:
    """A copy of ``value`` that ``json.dumps(..., allow_nan=False)`` accepts.

    dict keys become strings; lists, tuples and sets become lists (sets sorted); numpy arrays
    and scalars become lists and Python numbers; paths become strings; dataclass instances
    become dicts; non-finite floats become ``None``. Anything else raises ``TypeError``.
    """
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, int):
        return value
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, (set, frozenset)):
        return [jsonable(v) for v in sorted(value)]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, np.generic):
        return jsonable(value.item())
    if isinstance(value, PurePath):
        return str(value)
    if is_dataclass(value) and not isinstance(value, type):
        return jsonable(asdict(value))
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def dumps(value: Any, *, sort_keys: bool = True, indent: int | None = None) -> str:
    """JSON text of ``jsonable(value)`` (``json.dumps``' default separators: keys built from it
    stay what they were)."""
    return json.dumps(jsonable(value), sort_keys=sort_keys, indent=indent, allow_nan=False)
