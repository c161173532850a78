"""Labels out of a workspace: the CSV with the CPD vector of each scan."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from cpd_viewer.store import FeatureCache, LabelStore


def export_labels_csv(
    store: LabelStore,
    cache: FeatureCache,
    config_hash: str,
    path: str | os.PathLike[str],
    *,
    include_unlabelled: bool = False,
) -> int:
    """Current labels with the CPD vector under ``config_hash`` as CSV (atomically); returns the rows.

    Columns: ``LabelStore.export_labels_csv``.
    """
    return store.export_labels_csv(Path(path), cache.lookup(config_hash), include_unlabelled=include_unlabelled)


def export_labels_csv_bytes(
    store: LabelStore,
    cache: FeatureCache,
    config_hash: str,
    *,
    include_unlabelled: bool = False,
) -> bytes:
    """``export_labels_csv`` as bytes (the app's download), via a temporary file in the workspace."""
    with tempfile.TemporaryDirectory(dir=store.path.parent, prefix=".export-") as d:
        p = Path(d) / "labels.csv"
        export_labels_csv(store, cache, config_hash, p, include_unlabelled=include_unlabelled)
        return p.read_bytes()


__all__ = ["export_labels_csv", "export_labels_csv_bytes"]
