"""``LabelStore`` part: pipeline configs, the model registry (append-only) and predictions."""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from cpd_viewer.errors import StoreError

from ._base import (
    ACTIVE_MODEL_KEY,
    MODEL_FIELDS,
    StoreBase,
    check_name,
    check_opt_float,
    inserted_id,
    model_of,
)
from ._sqlite import utc_now
from .features import dumps_json
from .records import ModelRecord, Prediction


class ModelsMixin(StoreBase):
    """``put_config`` / ``get_config``, ``register_model`` and the active model, predictions."""

    # -- configs -----------------------------------------------------------------------------
    def put_config(self, cfg: Any) -> str:
        """Record a pipeline config (a config dataclass); returns its hash (``config_hash``)."""
        from cpd_viewer.config import config_hash, config_to_dict

        h = config_hash(cfg)
        text = json.dumps(config_to_dict(cfg), sort_keys=True)
        with self._db.transaction() as db:
            row = db.execute("SELECT config FROM configs WHERE hash = ?", (h,)).fetchone()
            if row is None:
                db.execute("INSERT INTO configs (hash, config, created_at) VALUES (?, ?, ?)", (h, text, utc_now()))
            elif json.loads(row[0]) != json.loads(text):
                raise StoreError(f"{self.path}: config hash {h} already stored with a different config")
        return h

    def get_config(self, config_hash: str) -> dict[str, Any] | None:
        """The config JSON recorded under this hash, or None."""
        with self._db.read() as db:
            row = db.execute("SELECT config FROM configs WHERE hash = ?", (config_hash,)).fetchone()
        return None if row is None else json.loads(row[0])

    # -- models and predictions ------------------------------------------------------------
    def register_model(
        self,
        *,
        config_hash: str,
        trainer: str,
        n_labels: int,
        metrics: Mapping[str, Any] | None = None,
        path: str | Path | None = None,
        training_set_id: str | None = None,
        note: str | None = None,
        activate: bool = False,
    ) -> int:
        """Add a trained model to the registry.

        Args:
            config_hash: Pipeline config its features came from.
            trainer: E.g. ``"lm"``, ``"adam"``.
            n_labels: Training samples.
            metrics: JSON-able metrics (CV RMSE in degrees/states/mm, ...).
            path: The saved model file.
            training_set_id: ``TrainingArrays.training_set_id``.
            note: Free text.
            activate: Also make it the active model (same transaction).

        Returns:
            The new version: 1 + the highest ever registered.
        """
        row = (utc_now(), check_name(config_hash, "config_hash"), check_name(trainer, "trainer"), int(n_labels),
               dumps_json(dict(metrics or {})), None if path is None else str(path), training_set_id, note)  # fmt: skip
        if row[3] < 0:
            raise ValueError(f"n_labels must be >= 0, got {n_labels}")
        with self._db.transaction() as db:
            cur = db.execute(
                """INSERT INTO models (created_at, config_hash, trainer, n_labels, metrics, path, training_set_id, note)
                   VALUES (?, ?, ?, ?, ?, ?, ?, ?)""",
                row,
            )
            version = inserted_id(cur)
            if activate:
                self._set_setting(db, ACTIVE_MODEL_KEY, str(version))
        return version

    def get_model(self, version: int) -> ModelRecord | None:
        """One registered model, or None."""
        with self._db.read() as db:
            row = db.execute(f"SELECT {MODEL_FIELDS} FROM models WHERE version = ?", (int(version),)).fetchone()
        return None if row is None else model_of(row)

    def list_models(self) -> list[ModelRecord]:
        """Every registered model, oldest first."""
        with self._db.read() as db:
            return [model_of(r) for r in db.execute(f"SELECT {MODEL_FIELDS} FROM models ORDER BY version")]

    def set_active_model(self, version: int | None) -> None:
        """Choose the model used for suggestions (None: no model).

        Raises:
            StoreError: No such version.
        """
        with self._db.transaction() as db:
            known = version is None or db.execute("SELECT 1 FROM models WHERE version = ?", (int(version),)).fetchone()
            if not known:
                raise StoreError(f"{self.path}: no model version {version}")
            self._set_setting(db, ACTIVE_MODEL_KEY, None if version is None else str(int(version)))

    def get_active_model(self) -> ModelRecord | None:
        """The active model, or None."""
        with self._db.read() as db:
            row = db.execute(
                f"SELECT {MODEL_FIELDS} FROM models WHERE version = "
                "(SELECT CAST(value AS INTEGER) FROM settings WHERE key = ?)",
                (ACTIVE_MODEL_KEY,),
            ).fetchone()
        return None if row is None else model_of(row)

    def put_predictions(self, model_version: int, predictions: Iterable[tuple[int, float, float | None]]) -> int:
        """Store a model's estimates (replacing earlier ones of that model), in one transaction.

        Args:
            model_version: A registered model.
            predictions: ``(scan_id, angle_deg, std_deg)``; std may be None.

        Returns:
            How many rows were written.
        """
        now = utc_now()
        rows = []
        for scan_id, angle, std in predictions:
            a = check_opt_float(angle, "predicted angle_deg")
            if a is None:
                raise ValueError(f"predicted angle_deg of scan {scan_id} is None")
            rows.append((int(scan_id), int(model_version), a, check_opt_float(std, "std_deg", nonneg=True), now))
        with self._db.transaction() as db:
            if db.execute("SELECT 1 FROM models WHERE version = ?", (int(model_version),)).fetchone() is None:
                raise StoreError(f"{self.path}: no model version {model_version}")
            known = {r[0] for r in db.execute("SELECT id FROM scans")}
            unknown = sorted({r[0] for r in rows} - known)
            if unknown:
                raise StoreError(f"{self.path}: predictions for unknown scan id(s) {unknown[:5]}")
            db.executemany(
                """INSERT INTO predictions (scan_id, model_version, angle_deg, std_deg, created_at)
                   VALUES (?, ?, ?, ?, ?)
                   ON CONFLICT (scan_id, model_version) DO UPDATE SET angle_deg = excluded.angle_deg,
                       std_deg = excluded.std_deg, created_at = excluded.created_at""",
                rows,
            )
        return len(rows)

    def get_predictions(self, model_version: int | None = None) -> dict[int, Prediction]:
        """scan id -> estimate of one model (the active one when None; empty without one)."""
        with self._db.read() as db:
            mv = self._active_version(db) if model_version is None else int(model_version)
            rows = db.execute(
                "SELECT scan_id, model_version, angle_deg, std_deg, created_at FROM predictions "
                "WHERE model_version = ?",
                (mv,),
            ).fetchall()
        return {r[0]: Prediction(*r) for r in rows}

    def get_prediction(self, scan_id: int, model_version: int | None = None) -> Prediction | None:
        """One scan's estimate by one model (the active one when None)."""
        with self._db.read() as db:
            mv = self._active_version(db) if model_version is None else int(model_version)
            row = db.execute(
                "SELECT scan_id, model_version, angle_deg, std_deg, created_at FROM predictions "
                "WHERE scan_id = ? AND model_version = ?",
                (int(scan_id), mv),
            ).fetchone()
        return None if row is None else Prediction(*row)


__all__ = ["ModelsMixin"]
