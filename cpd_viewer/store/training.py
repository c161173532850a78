"""``LabelStore`` part: the current labels usable for training, joined with cached features."""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ._base import StoreBase
from .records import TrainingRow

if TYPE_CHECKING:
    from .features import FeatureCache


@dataclass(frozen=True)
class TrainingArrays:
    """Current labels joined with cached features: what a model is fitted on."""

    X: np.ndarray
    """Shape (n, p) float32 features."""
    y: np.ndarray
    """Shape (n,) float64 bolt angles (degrees)."""
    groups: np.ndarray
    """Shape (n,) str: fastener id (``"scan<id>"`` when unknown), for fastener-grouped splits."""
    directions: np.ndarray
    """Shape (n,) str: 'tighten' / 'loosen'."""
    scan_ids: np.ndarray
    """Shape (n,) int64."""
    training_set_id: str
    """16 hex digits identifying the (scan content, label) set used."""
    excluded: dict[int, str]
    """Labelled scans left out: scan id -> reason (pipeline failure, features not computed)."""


class TrainingMixin(StoreBase):
    """``training_set`` (labels, flags, stage status) and ``training_arrays`` (with features)."""

    def training_set(self, config_hash: str | None = None, *, include_unsure: bool = True) -> list[TrainingRow]:
        """Current labels usable for training, by scan id.

        Scans flagged ``bad_scan`` are excluded. Labels are physical truth, so labels made under
        any config count; with ``config_hash`` given, scans whose pipeline failed under that
        config (``stage_status``) are excluded too.

        Args:
            config_hash: The config to train under.
            include_unsure: Keep scans flagged ``unsure``.
        """
        where = ["NOT EXISTS (SELECT 1 FROM current_flags f WHERE f.scan_id = s.id AND f.flag = 'bad_scan')"]
        args: list[Any] = []
        if not include_unsure:
            where.append("NOT EXISTS (SELECT 1 FROM current_flags f WHERE f.scan_id = s.id AND f.flag = 'unsure')")
        if config_hash is not None:
            where.append(
                "NOT EXISTS (SELECT 1 FROM stage_status st "
                "WHERE st.scan_id = s.id AND st.config_hash = ? AND st.ok = 0)"
            )
            args.append(config_hash)
        with self._db.read() as db:
            rows = db.execute(
                f"""SELECT s.id, s.sha256, s.path, s.fastener_id, l.angle_deg, l.direction
                    FROM scans s JOIN current_labels l ON l.scan_id = s.id
                    WHERE {" AND ".join(where)} ORDER BY s.id""",
                args,
            ).fetchall()
        return [TrainingRow(*r) for r in rows]

    @staticmethod
    def training_set_id(rows: Iterable[TrainingRow]) -> str:
        """16 hex digits over the sorted (content hash, angle, direction) of a training set."""
        lines = sorted(f"{r.sha256}:{r.angle_deg}:{r.direction}" for r in rows)
        return hashlib.sha256("\n".join(lines).encode()).hexdigest()[:16]

    def training_arrays(self, config_hash: str, cache: FeatureCache, *, include_unsure: bool = True) -> TrainingArrays:
        """``training_set(config_hash)`` joined with the cached features of that config.

        Scans whose pipeline failed or whose features are not cached yet are excluded and listed
        in ``excluded``, never zero-filled.
        """
        rows = self.training_set(config_hash, include_unsure=include_unsure)
        m = cache.load_matrix([r.sha256 for r in rows], config_hash)
        by_sha = {r.sha256: r for r in rows}
        kept = [by_sha[s] for s in m.sha256]
        excluded = {by_sha[s].scan_id: f"pipeline failed: {why}" for s, why in m.failed.items()}
        excluded.update({by_sha[s].scan_id: "features not computed" for s in m.missing})
        return TrainingArrays(
            X=m.X,
            y=np.array([r.angle_deg for r in kept], dtype=np.float64),
            groups=np.array([r.fastener_id or f"scan{r.scan_id}" for r in kept], dtype=str),
            directions=np.array([r.direction for r in kept], dtype=str),
            scan_ids=np.array([r.scan_id for r in kept], dtype=np.int64),
            training_set_id=self.training_set_id(kept),
            excluded=dict(sorted(excluded.items())),
        )


__all__ = ["TrainingArrays", "TrainingMixin"]
