"""The workspace store: labels database and feature cache (SQLite; no GUI, torch or viser).

- ``LabelStore``: ``WORKSPACE/cpd_viewer.sqlite``: scans, append-only label and flag history
  (with undo), configs, the model registry, predictions, stage status and the feature index.
- ``FeatureCache``: ``WORKSPACE/features/features.sqlite``: float32 feature vectors (or failure
  records) per (scan sha256, pipeline config hash), safe for parallel extraction processes.
- ``sha256_file``: the content hash that identifies a scan in both.
- ``read_csv_rows`` / ``row_label`` / ``parse_direction`` / ``parse_angle``: the one CSV label
  reader (labels CSV imports and scan manifests accept the same spellings).
- ``LinePosition`` / ``Inspection`` / ``InspectionRow`` / ``ScanEstimate``: the line's records
  (``store.line``: fasteners by position, inspections, batch estimates).
"""

from .features import CacheEntry as CacheEntry
from .features import CacheStats as CacheStats
from .features import FeatureCache as FeatureCache
from .features import FeatureMatrix as FeatureMatrix
from .features import sha256_file as sha256_file
from .labels import DB_FILE as DB_FILE
from .labels import LabelStore as LabelStore
from .labels_csv import ImportReport as ImportReport
from .labels_csv import parse_angle as parse_angle
from .labels_csv import parse_direction as parse_direction
from .labels_csv import read_csv_rows as read_csv_rows
from .labels_csv import row_label as row_label
from .line import Inspection as Inspection
from .line import InspectionRow as InspectionRow
from .line import LineFastener as LineFastener
from .line import LinePosition as LinePosition
from .line import ScanEstimate as ScanEstimate
from .records import Counts as Counts
from .records import FlagEvent as FlagEvent
from .records import LabelEvent as LabelEvent
from .records import ModelRecord as ModelRecord
from .records import Prediction as Prediction
from .records import Scan as Scan
from .records import ScanFilter as ScanFilter
from .records import ScanRow as ScanRow
from .records import StageStatus as StageStatus
from .records import TrainingRow as TrainingRow
from .references import Reference as Reference
from .schema import ANGLES_DEG as ANGLES_DEG
from .schema import DIRECTIONS as DIRECTIONS
from .schema import FLAGS as FLAGS
from .schema import MIGRATIONS as MIGRATIONS
from .schema import SCHEMA_VERSION as SCHEMA_VERSION
from .schema import nearest_state_deg as nearest_state_deg
from .stage_status import SyncReport as SyncReport
from .training import TrainingArrays as TrainingArrays
