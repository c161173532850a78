"""The workspace database schema, as an append-only list of migrations.

``MIGRATIONS[v]`` upgrades ``PRAGMA user_version`` v -> v + 1. Never edit a shipped entry: append
one (``tests/store/test_migrations.py`` compares entry 0 with the frozen v1 fixture). A migration
runs inside one ``BEGIN IMMEDIATE`` transaction, so it applies completely or not at all.

v1 is the first shape (STYLE.md section 5): scans and label events. v2 is the workspace store of
issue 4: scan metadata, the undo ('retract') events, flags, configs, models, predictions, the
feature-cache index and per-config stage status, with triggers that keep the history append-only.

Tables (v2):

- ``scans``: one row per scan *content* (``sha256`` UNIQUE); ``meta`` is JSON (synthetic truth such
  as ``true_angle_deg``). ``sha256`` cannot be updated; a scan with events cannot be deleted (FK).
- ``label_events`` (append-only): ``kind = 'label'`` records a state; ``kind = 'retract'`` cancels
  the label event ``retracts`` (undo), copying its angle/direction. A label is retracted at most
  once (unique index). The current label of a scan is its latest label event not retracted
  (view ``current_labels``).
- ``flag_events`` (append-only): ``'unsure'``/``'bad_scan'`` raise a flag; ``'clear'`` lowers every
  flag raised before it, or only ``clears`` when that is set (view ``current_flags``).
- ``configs``: pipeline config hash -> JSON. ``models`` (append-only): the registry, integer
  versions from AUTOINCREMENT (monotonic, never reused). ``settings``: key/value
  (``active_model_version``).
- ``predictions``: one estimate per (scan, model version), replaced when re-predicted (not history).
- ``features``: index of the feature cache entries per (scan content, config hash).
- ``stage_status``: per (scan, config hash) whether the pipeline ran and, if not, which stage failed.

Tables (v4, the line: ``cpd_viewer.store.line``):

- ``line_fasteners``: one physical fastener (``key``: an explicit id or its position; the
  ``fastener_id`` of its scans), where it is (line, track, kilometre point, sleeper, side,
  position). Its reference scan is the one the store keeps per fastener (``store.references``).
- ``inspections``: one inspection run (id, time); the model version, config and feature key of
  its last batch, which select its estimates.
- ``inspection_scans``: the scan of each fastener in an inspection.
- ``scan_estimates``: a batch's estimate of a scan's content by a model under a feature key
  (angle, uncertainty, flags) or the stage that failed; the reference-relative estimate beside it.
"""

from __future__ import annotations

APPLICATION_ID = 0x43504456  # "CPDV" in PRAGMA application_id: this file is a cpd_viewer workspace
ANGLES_DEG: tuple[int, ...] = (0, 45, 90, 135, 180, 225, 270)
STATE_HALF_WIDTH_DEG = 22.5
"""Half the spacing of the states: an estimate within this of a state is read as that state."""


def nearest_state_deg(angle_deg: float) -> int:
    """The state an estimate is read as: clipped to the 0-270 degree scale, then the nearest
    state (a tie half-way between two goes to the lower one)."""
    shown = min(max(float(angle_deg), ANGLES_DEG[0]), ANGLES_DEG[-1])
    return min(ANGLES_DEG, key=lambda a: abs(a - shown))


"""The labelled bolt angles (degrees; 0 = fully loose, 270 = fully tight): states 1..7."""
DIRECTIONS: tuple[str, ...] = ("tighten", "loosen")
FLAGS: tuple[str, ...] = ("unsure", "bad_scan")

_NOW = "strftime('%Y-%m-%dT%H:%M:%fZ', 'now')"  # the same format as _sqlite.utc_now()


def _append_only(table: str) -> tuple[str, str]:
    return (
        f"CREATE TRIGGER {table}_no_update BEFORE UPDATE ON {table} "
        f"BEGIN SELECT RAISE(ABORT, '{table} is append-only: add a new event instead'); END",
        f"CREATE TRIGGER {table}_no_delete BEFORE DELETE ON {table} "
        f"BEGIN SELECT RAISE(ABORT, '{table} is append-only: add a new event instead'); END",
    )


MIGRATIONS: list[tuple[str, ...]] = [
    # v0 -> v1: scans and label events (shipped; never edit).
    (
        f"PRAGMA application_id = {APPLICATION_ID}",
        "CREATE TABLE scans (id INTEGER PRIMARY KEY, path TEXT NOT NULL, sha256 TEXT NOT NULL UNIQUE)",
        """CREATE TABLE label_events (id INTEGER PRIMARY KEY, scan_id INTEGER NOT NULL REFERENCES scans,
            angle_deg INTEGER NOT NULL CHECK (angle_deg IN (0, 45, 90, 135, 180, 225, 270)),
            direction TEXT NOT NULL CHECK (direction IN ('tighten', 'loosen')),
            annotator TEXT NOT NULL, created_at TEXT NOT NULL,
            config_hash TEXT NOT NULL, model_version INTEGER)""",
        "CREATE INDEX label_events_scan ON label_events (scan_id, id)",
    ),
    # v1 -> v2: the workspace store.
    (
        # scans: metadata. added_at of migrated scans: their first label, else the migration time.
        "ALTER TABLE scans ADD COLUMN fastener_id TEXT",
        "ALTER TABLE scans ADD COLUMN fastener_type TEXT",
        "ALTER TABLE scans ADD COLUMN units TEXT",
        "ALTER TABLE scans ADD COLUMN n_points INTEGER CHECK (n_points IS NULL OR n_points >= 0)",
        "ALTER TABLE scans ADD COLUMN added_at TEXT NOT NULL DEFAULT ''",
        "ALTER TABLE scans ADD COLUMN source TEXT",
        "ALTER TABLE scans ADD COLUMN meta TEXT NOT NULL DEFAULT '{}' CHECK (json_valid(meta))",
        f"""UPDATE scans SET added_at = coalesce(
            (SELECT min(created_at) FROM label_events e WHERE e.scan_id = scans.id), {_NOW})""",
        "CREATE INDEX scans_fastener ON scans (fastener_id, id)",
        """CREATE TRIGGER scans_sha256_fixed BEFORE UPDATE OF sha256 ON scans WHEN NEW.sha256 != OLD.sha256
            BEGIN SELECT RAISE(ABORT, 'scans.sha256 identifies the content and cannot change'); END""",
        # label_events: undo, the suggestion that was shown, blind mode, a note.
        "ALTER TABLE label_events ADD COLUMN kind TEXT NOT NULL DEFAULT 'label' CHECK (kind IN ('label', 'retract'))",
        "ALTER TABLE label_events ADD COLUMN retracts INTEGER REFERENCES label_events (id)",
        "ALTER TABLE label_events ADD COLUMN suggestion_deg REAL",
        """ALTER TABLE label_events ADD COLUMN suggestion_std_deg REAL
            CHECK (suggestion_std_deg IS NULL OR suggestion_std_deg >= 0)""",
        "ALTER TABLE label_events ADD COLUMN blind INTEGER NOT NULL DEFAULT 0 CHECK (blind IN (0, 1))",
        "ALTER TABLE label_events ADD COLUMN note TEXT",
        "CREATE INDEX label_events_scan_kind ON label_events (scan_id, kind, id)",
        "CREATE UNIQUE INDEX label_events_retracts ON label_events (retracts) WHERE retracts IS NOT NULL",
        """CREATE TRIGGER label_events_retract_valid BEFORE INSERT ON label_events
            WHEN (NEW.kind = 'retract') != (NEW.retracts IS NOT NULL)
              OR (NEW.kind = 'retract' AND NOT EXISTS (SELECT 1 FROM label_events t
                    WHERE t.id = NEW.retracts AND t.kind = 'label' AND t.scan_id = NEW.scan_id))
            BEGIN SELECT RAISE(ABORT, 'a retract event must name one label event of the same scan'); END""",
        *_append_only("label_events"),
        """CREATE VIEW current_labels AS
            SELECT l.* FROM label_events l
            WHERE l.kind = 'label' AND l.id = (
                SELECT max(x.id) FROM label_events x
                WHERE x.scan_id = l.scan_id AND x.kind = 'label'
                  AND NOT EXISTS (SELECT 1 FROM label_events r WHERE r.retracts = x.id))""",
        # flags
        """CREATE TABLE flag_events (id INTEGER PRIMARY KEY,
            scan_id INTEGER NOT NULL REFERENCES scans (id),
            flag TEXT NOT NULL CHECK (flag IN ('unsure', 'bad_scan', 'clear')),
            clears TEXT CHECK (clears IS NULL OR (flag = 'clear' AND clears IN ('unsure', 'bad_scan'))),
            reason TEXT, annotator TEXT NOT NULL, created_at TEXT NOT NULL)""",
        "CREATE INDEX flag_events_scan ON flag_events (scan_id, flag, id)",
        *_append_only("flag_events"),
        """CREATE VIEW current_flags AS
            SELECT f.* FROM flag_events f
            WHERE f.flag != 'clear'
              AND f.id = (SELECT max(x.id) FROM flag_events x WHERE x.scan_id = f.scan_id AND x.flag = f.flag)
              AND NOT EXISTS (SELECT 1 FROM flag_events c WHERE c.scan_id = f.scan_id AND c.flag = 'clear'
                              AND c.id > f.id AND (c.clears IS NULL OR c.clears = f.flag))""",
        # configs, models, settings
        """CREATE TABLE configs (hash TEXT PRIMARY KEY, config TEXT NOT NULL CHECK (json_valid(config)),
            created_at TEXT NOT NULL)""",
        """CREATE TABLE models (version INTEGER PRIMARY KEY AUTOINCREMENT, created_at TEXT NOT NULL,
            config_hash TEXT NOT NULL, trainer TEXT NOT NULL,
            n_labels INTEGER NOT NULL CHECK (n_labels >= 0),
            metrics TEXT NOT NULL DEFAULT '{}' CHECK (json_valid(metrics)),
            path TEXT, training_set_id TEXT, note TEXT)""",
        *_append_only("models"),
        "CREATE TABLE settings (key TEXT PRIMARY KEY, value TEXT NOT NULL) WITHOUT ROWID",
        # predictions: current estimates, not history
        """CREATE TABLE predictions (scan_id INTEGER NOT NULL REFERENCES scans (id),
            model_version INTEGER NOT NULL REFERENCES models (version),
            angle_deg REAL NOT NULL, std_deg REAL CHECK (std_deg IS NULL OR std_deg >= 0),
            created_at TEXT NOT NULL, PRIMARY KEY (scan_id, model_version)) WITHOUT ROWID""",
        "CREATE INDEX predictions_uncertain ON predictions (model_version, std_deg DESC)",
        # feature-cache index and stage status per pipeline config
        """CREATE TABLE features (id INTEGER PRIMARY KEY, sha256 TEXT NOT NULL, config_hash TEXT NOT NULL,
            n INTEGER NOT NULL CHECK (n > 0), path TEXT, created_at TEXT NOT NULL,
            UNIQUE (sha256, config_hash))""",
        """CREATE TABLE stage_status (scan_id INTEGER NOT NULL REFERENCES scans (id),
            config_hash TEXT NOT NULL, ok INTEGER NOT NULL CHECK (ok IN (0, 1)),
            failed_stage TEXT, message TEXT, updated_at TEXT NOT NULL,
            CHECK ((ok = 1) = (failed_stage IS NULL)),
            PRIMARY KEY (scan_id, config_hash)) WITHOUT ROWID""",
        "CREATE INDEX stage_status_failed ON stage_status (config_hash, ok)",
    ),
    # v2 -> v3: several annotators (cpd_viewer/store/leases.py, cpd_viewer/store/agreement.py).
    # scan_leases: who is looking at a scan now (not history: a lease is replaced, released, expires).
    # golden_scans: planted scans of known state that every annotator's labels are checked against.
    (
        """CREATE TABLE scan_leases (scan_id INTEGER PRIMARY KEY REFERENCES scans (id),
            holder TEXT NOT NULL, expires_at REAL NOT NULL)""",
        """CREATE TABLE golden_scans (scan_id INTEGER PRIMARY KEY REFERENCES scans (id),
            angle_deg INTEGER NOT NULL CHECK (angle_deg IN (0, 45, 90, 135, 180, 225, 270)),
            direction TEXT CHECK (direction IS NULL OR direction IN ('tighten', 'loosen')),
            created_at TEXT NOT NULL)""",
    ),
    # v3 -> v4: the line (issue 10): fasteners by position, inspections, batch estimates.
    (
        # A physical fastener: its identity is its key (an explicit id, or its position on the
        # line; scans.fastener_id of its scans); the position columns say where it is. Its
        # reference scan is the store's one record of references (settings 'reference:<key>').
        """CREATE TABLE line_fasteners (id INTEGER PRIMARY KEY, key TEXT NOT NULL UNIQUE CHECK (key != ''),
            line TEXT, track TEXT, km REAL, sleeper INTEGER, side TEXT, position TEXT, created_at TEXT NOT NULL)""",
        "CREATE INDEX line_fasteners_km ON line_fasteners (line, track, km, sleeper)",
        # One inspection run; the model/config of its last batch define its estimates.
        """CREATE TABLE inspections (id TEXT PRIMARY KEY CHECK (id != ''), inspected_at TEXT,
            created_at TEXT NOT NULL, source TEXT, note TEXT,
            model_version INTEGER REFERENCES models (version), config_hash TEXT, feature_key TEXT,
            batch_at TEXT) WITHOUT ROWID""",
        # Which scan shows which fastener in which inspection (a re-scan replaces it).
        """CREATE TABLE inspection_scans (inspection_id TEXT NOT NULL REFERENCES inspections (id),
            fastener_id INTEGER NOT NULL REFERENCES line_fasteners (id),
            scan_id INTEGER NOT NULL REFERENCES scans (id), scanned_at TEXT, recorded_at TEXT NOT NULL,
            PRIMARY KEY (inspection_id, fastener_id)) WITHOUT ROWID""",
        "CREATE INDEX inspection_scans_scan ON inspection_scans (scan_id)",
        # A batch's estimate of one scan's content by one model (or why there is none); the
        # reference-relative estimate beside the absolute one where a reference scan exists.
        """CREATE TABLE scan_estimates (scan_id INTEGER NOT NULL REFERENCES scans (id),
            model_version INTEGER NOT NULL REFERENCES models (version), feature_key TEXT NOT NULL,
            ok INTEGER NOT NULL CHECK (ok IN (0, 1)), failed_stage TEXT, message TEXT,
            angle_deg REAL, std_deg REAL CHECK (std_deg IS NULL OR std_deg >= 0),
            flags TEXT NOT NULL DEFAULT '[]' CHECK (json_valid(flags)),
            reference_scan_id INTEGER REFERENCES scans (id), relative_angle_deg REAL, relative_std_deg REAL,
            relative_method TEXT, created_at TEXT NOT NULL,
            CHECK ((ok = 1) = (failed_stage IS NULL)), CHECK (ok = 0 OR angle_deg IS NOT NULL),
            PRIMARY KEY (scan_id, model_version, feature_key)) WITHOUT ROWID""",
    ),
]

SCHEMA_VERSION = len(MIGRATIONS)
"""The schema version this code writes (``PRAGMA user_version``)."""
