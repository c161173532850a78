"""The training set beside each model, so every suggestion can say when it is ambiguous or novel.

A retrain writes the model's inputs and labels next to its weights (``<weights>.neighbours.npz``);
a suggestion checks its input against them (``evaluation.ambiguity``): *ambiguous* when the
training scans with features like this one differ by more than a state, *novel* when it is unlike
every training scan (another fastener type, vehicle or a failure the checks did not catch). A
model without the file (trained before it existed, or a retrain killed between the two writes)
gives suggestions without these flags.
"""

from __future__ import annotations

import io
import threading
from pathlib import Path

import numpy as np

from cpd_viewer.atomic import write_bytes
from cpd_viewer.evaluation.ambiguity import NeighbourIndex, flag_messages

SUFFIX = ".neighbours.npz"

_lock = threading.Lock()
_indexes: dict[tuple[str, float], NeighbourIndex] = {}


def neighbours_path(weights: Path) -> Path:
    """Where a model's training set lies (beside its weights file)."""
    return weights.with_suffix(SUFFIX)


def save_training_set(weights: Path, X: np.ndarray, y: np.ndarray) -> Path:
    """Write the model's training inputs (float32) and labels beside its weights, atomically."""
    buf = io.BytesIO()
    np.savez_compressed(buf, X=np.asarray(X, np.float32), y=np.asarray(y, np.float64))
    return write_bytes(neighbours_path(weights), buf.getvalue())


def index_for(weights: Path) -> NeighbourIndex | None:
    """The model's training set, ready to check against (cached per file); None without one or
    when it cannot be read."""
    p = neighbours_path(weights)
    try:
        key = (str(p), p.stat().st_mtime)
    except OSError:
        return None
    with _lock:
        if key in _indexes:
            return _indexes[key]
    try:
        with np.load(p) as z:
            idx = NeighbourIndex(z["X"].astype(np.float64), z["y"])
    except (OSError, ValueError, KeyError):
        return None
    with _lock:
        _indexes[key] = idx
    return idx


def flags_for(weights: Path | None, x: np.ndarray) -> tuple[str, ...]:
    """The ambiguous / novel flags of one model input (empty without the model's training set
    or when its width differs)."""
    idx = None if weights is None else index_for(weights)
    if idx is None or idx.n_features != np.asarray(x).size:
        return ()
    return flag_messages(idx.check(np.asarray(x, np.float64).reshape(1, -1)))


__all__ = ["SUFFIX", "flags_for", "index_for", "neighbours_path", "save_training_set"]
