"""What ``cpd-viewer evaluate`` and ``sweep`` run on: a list of labelled scans grouped by fastener.

Three kinds, one interface (:class:`Dataset`):

* **A directory written by** ``cpd-viewer synth`` (``manifest.csv`` + scan files): labels and
  truth (``true_angle_deg``, ``arch_gap_mm`` ...) come from the manifest.
* **A manifest of real scans** (a CSV file): one row per scan with a path column (``scan`` or
  ``path``, relative to the CSV's directory), a fastener column (``fastener_id`` or
  ``fastener``) and ``angle_deg`` (0, 45, ..., 270); optional ``direction`` (tighten/loosen),
  ``repeat``, ``units`` (of the file, default auto) and any numeric truth columns.
* **A virtual synthetic dataset** (:class:`SynthDataset`, ``--synth 50x5``): the paper's
  protocol over N fasteners, each scan generated in the extraction worker from
  ``(seed, fastener, scan index)`` and thrown away once its features are cached, so 3,500
  full-resolution scans never need 50 GB of files.

Every scan has an identity for the feature cache: the sha256 of its file, or of the generated
scan's array bytes (:func:`array_sha256`). Looking that up again must not cost a re-generation
or a re-read, so the extractor keeps a small *index* in the same cache (see
``cpd_viewer.evaluation.extract``): virtual scan key or (path, size, mtime) -> sha256 (+ truth).
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import re
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cpd_viewer.errors import CpdError
from cpd_viewer.provenance import source_fingerprint

ANGLES_DEG = (0, 45, 90, 135, 180, 225, 270)
DIRECTIONS = ("tighten", "loosen")
_SYNTH_RE = re.compile(r"^\s*(\d+)\s*(?:[xX]\s*(\d+))?\s*$")


class DatasetError(CpdError):
    """A dataset path, manifest or ``--synth`` spec is unusable (one line naming it and why)."""


@dataclass(frozen=True, eq=False)
class ScanItem:
    """One labelled scan of a dataset."""

    scan_id: str
    """Stable name within the dataset: the file's path relative to the manifest, or the virtual
    scan's protocol name (``f003_s012_tighten_090_r2``)."""
    fastener: str
    """Group id: all scans of one physical fastener (splits never separate them)."""
    angle_deg: float
    """The label: nominal bolt angle (0 ... 270 degrees; state = 1 + angle / 45)."""
    direction: str
    """'tighten', 'loosen', or '' when the manifest does not say."""
    repeat: int
    """Repeat number within (state, direction), 0-based ('repeat 1' of the paper is 0)."""
    order: int
    """Position within the fastener's acquisition sequence."""
    truth: Mapping[str, float] = field(default_factory=dict)
    """Known truth where there is some (``true_angle_deg``, ``arch_gap_mm`` ...)."""
    path: str | None = None
    """Absolute scan file path (None for virtual scans)."""
    units: str = "auto"
    """Units of the scan file (``load_scan``)."""

    @property
    def state(self) -> int:
        """Tightness state 1-7 of the nominal angle."""
        return int(round(self.angle_deg / 45.0)) + 1


def array_sha256(grid: npt.ArrayLike) -> str:
    """sha256 of a generated scan: its dtype, shape and C-order bytes (NaN holes included).

    Args:
        grid: The scan array as generated, e.g. the (H, W, 3) float64 organized grid.

    Returns:
        64 lowercase hex digits.
    """
    a = np.ascontiguousarray(grid)
    h = hashlib.sha256(f"{a.dtype.str}{a.shape}".encode())
    h.update(a.tobytes())
    return h.hexdigest()


class Dataset:
    """A list of labelled scans grouped by fastener (subclasses say where the scans come from)."""

    kind: str = "dataset"
    items: list[ScanItem]
    pitch_mm: float = 3.0
    """Thread pitch (mm per turn) converting degrees to bolt travel mm."""

    def fastener_ids(self) -> list[str]:
        """Fastener ids in first-appearance order."""
        return list(dict.fromkeys(it.fastener for it in self.items))

    def by_fastener(self) -> dict[str, list[ScanItem]]:
        """Items per fastener, in acquisition order."""
        out: dict[str, list[ScanItem]] = {}
        for it in self.items:
            out.setdefault(it.fastener, []).append(it)
        for v in out.values():
            v.sort(key=lambda it: it.order)
        return out

    def reference(self, fastener: str) -> ScanItem | None:
        """The fastener's fully-loose reference scan: its first 0-degree tightening scan.

        Falls back to the first 0-degree scan of any direction; None when it has none.
        """
        items = [it for it in self.by_fastener().get(fastener, []) if it.angle_deg == 0]
        if not items:
            return None
        tight = [it for it in items if it.direction == "tighten"] or items
        return min(tight, key=lambda it: (it.repeat, it.order))

    def describe(self) -> dict[str, Any]:
        """JSON-able summary (kind, size, where it came from)."""
        return {
            "kind": self.kind,
            "n_scans": len(self.items),
            "n_fasteners": len(self.fastener_ids()),
            "pitch_mm": self.pitch_mm,
        }

    def index_key(self, item: ScanItem) -> str | None:
        """64-hex key under which the cache index remembers this scan's sha256 (None: no index)."""
        return None

    def load(self, item: ScanItem) -> tuple[Any, str, dict[str, Any]]:
        """In a worker: (Scan, sha256, truth learnt while loading: numbers, and for synthetic
        scans the whole ``SynthTruth`` under ``SYNTH_TRUTH_KEY``). Raises ``ScanLoadError``."""
        raise NotImplementedError


# -- files --------------------------------------------------------------------------------------


def _float(v: str | None) -> float | None:
    if v is None or str(v).strip() == "":
        return None
    try:
        x = float(v)
    except ValueError:
        return None
    return x if math.isfinite(x) else None


class FileDataset(Dataset):
    """Scans on disk listed by a manifest CSV (a ``cpd-viewer synth`` directory or real scans).

    Args:
        path: A directory holding ``manifest.csv``, or a manifest CSV file.
        pitch_mm: Thread pitch; default: ``synth_config.json``'s when present, else 3 mm.

    Raises:
        DatasetError: No manifest, missing columns, bad labels, missing scan files.
    """

    kind = "manifest"
    _TRUTH_SKIP = {
        "scan",
        "path",
        "fastener_id",
        "fastener",
        "angle_deg",
        "direction",
        "repeat",
        "units",
        "index",
        "state",
    }

    def __init__(self, path: str | os.PathLike[str], *, pitch_mm: float | None = None) -> None:
        p = Path(path)
        manifest = p / "manifest.csv" if p.is_dir() else p
        if not manifest.is_file():
            raise DatasetError(f"{p}: no manifest.csv (a dataset is a `cpd-viewer synth` directory or a manifest CSV)")
        self.manifest = manifest.resolve()
        root = self.manifest.parent
        cfg_path = root / "synth_config.json"
        self.synth_config: dict[str, Any] | None = None
        if cfg_path.is_file():
            try:
                self.synth_config = json.loads(cfg_path.read_text(encoding="utf-8"))
            except (OSError, json.JSONDecodeError):
                self.synth_config = None
        if self.synth_config is not None:
            self.kind = "synth-dir"
        if pitch_mm is None:
            pitch_mm = float((self.synth_config or {}).get("fastener", {}).get("thread_pitch_mm", 3.0))
        self.pitch_mm = float(pitch_mm)
        try:
            with open(self.manifest, newline="", encoding="utf-8") as fh:
                rows = list(csv.DictReader(fh))
        except (OSError, UnicodeDecodeError, csv.Error) as err:
            raise DatasetError(f"{self.manifest}: cannot read ({err})") from err
        if not rows:
            raise DatasetError(f"{self.manifest}: no rows")
        cols = set(rows[0])
        path_col = next((c for c in ("scan", "path") if c in cols), None)
        fast_col = next((c for c in ("fastener_id", "fastener") if c in cols), None)
        missing = [
            n
            for n, c in (
                ("scan or path", path_col),
                ("fastener_id or fastener", fast_col),
                ("angle_deg", "angle_deg" if "angle_deg" in cols else None),
            )
            if c is None
        ]
        if missing:
            raise DatasetError(f"{self.manifest}: missing column(s) {', '.join(missing)}")
        items: list[ScanItem] = []
        counters: dict[str, int] = {}
        for line, row in enumerate(rows, start=2):
            a = _float(row.get("angle_deg"))
            if a is None or not any(abs(a - s) < 1e-6 for s in ANGLES_DEG):
                raise DatasetError(
                    f"{self.manifest}:{line}: angle_deg {row.get('angle_deg')!r} is not one of {ANGLES_DEG}"
                )
            direction = (row.get("direction") or "").strip().lower()
            if direction not in ("", *DIRECTIONS):
                raise DatasetError(f"{self.manifest}:{line}: direction {direction!r} is not tighten or loosen")
            fid = str(row[fast_col]).strip()
            if not fid:
                raise DatasetError(f"{self.manifest}:{line}: empty {fast_col}")
            rel = str(row[path_col]).strip()
            fpath = (root / rel).resolve()
            if not fpath.is_file():
                raise DatasetError(f"{self.manifest}:{line}: scan file {rel} not found")
            rep = _float(row.get("repeat"))
            order = counters.get(fid, 0)
            counters[fid] = order + 1
            truth = {
                k: v for k, v in ((k, _float(x)) for k, x in row.items() if k not in self._TRUTH_SKIP) if v is not None
            }
            items.append(
                ScanItem(
                    scan_id=rel,
                    fastener=fid,
                    angle_deg=float(round(a)),
                    direction=direction,
                    repeat=int(rep) if rep is not None else 0,
                    order=order,
                    truth=truth,
                    path=str(fpath),
                    units=(row.get("units") or "auto").strip() or "auto",
                )
            )
        self.items = items

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "manifest": str(self.manifest)}

    def index_key(self, item: ScanItem) -> str | None:
        assert item.path is not None
        st = os.stat(item.path)
        return hashlib.sha256(f"file|{item.path}|{st.st_size}|{st.st_mtime_ns}".encode()).hexdigest()

    def load(self, item: ScanItem) -> tuple[Any, str, dict[str, Any]]:
        from cpd_viewer.io import load_scan
        from cpd_viewer.store.features import sha256_file

        assert item.path is not None
        sha = sha256_file(item.path)
        return load_scan(item.path, units=item.units), sha, {}


# -- virtual synthetic --------------------------------------------------------------------------


def parse_synth_spec(text: str) -> tuple[int, int]:
    """``"50x5"`` -> (50 fasteners, 5 repeats); ``"4"`` -> (4, 5).

    Raises:
        DatasetError: Not ``N`` or ``NxR`` with N, R >= 1.
    """
    m = _SYNTH_RE.match(str(text))
    if not m:
        raise DatasetError(f"--synth {text!r}: expected N_FASTENERS or N_FASTENERSxREPEATS, e.g. 50x5")
    n, r = int(m.group(1)), int(m.group(2) or 5)
    if n < 1 or r < 1:
        raise DatasetError(f"--synth {text!r}: need at least 1 fastener and 1 repeat")
    return n, r


def synth_configs(sets: list[str], scale: float, world: str = "default") -> tuple[Any, Any]:
    """(ScannerConfig, FastenerConfig) of ``world`` (``synth.worlds``) at ``scale`` with
    ``scanner.x=v`` / ``fastener.x=v`` overrides.

    Values are converted by each field's type (``cpd_viewer.config.override``), as ``cpd-viewer synth --set``.

    Raises:
        ValueError: A malformed override, an unknown field or a bad value (one line naming ``--synth-set``).
    """
    from cpd_viewer.config import override
    from cpd_viewer.synth.worlds import world as get_world

    w = get_world(world, scale=scale)
    cfgs = override({"scanner": w.scanner, "fastener": w.fastener}, sets, option="--synth-set")
    return cfgs["scanner"], cfgs["fastener"]


_FASTENER_CACHE: dict[tuple[str, int], Any] = {}

SYNTH_TRUTH_KEY = "_synth_truth"
"""Key of the whole ``SynthTruth`` in the truth dict ``SynthDataset.load`` returns (for the floor
methods; removed before the truth is cached)."""


class SynthDataset(Dataset):
    """The paper's protocol on the synthetic WJ-8 scanner, generated scan by scan (no files).

    Args:
        n_fasteners: Fasteners (the paper: 50).
        repeats: Scans per state and direction (the paper: 5): 14 x repeats scans per fastener.
        seed: Everything derives from it (the ``cpd-viewer synth`` generator, same scans).
        scale: Camera resolution factor (1 = 1280 x 1024).
        sets: ``scanner.FIELD=VALUE`` / ``fastener.FIELD=VALUE`` overrides (as ``synth --set``).
        world: The synthetic world (``cpd_viewer.synth.worlds``: a fastener family, its
            tolerances and a camera), before the overrides.
    """

    kind = "synth-virtual"

    def __init__(
        self,
        n_fasteners: int,
        repeats: int = 5,
        *,
        seed: int = 0,
        scale: float = 1.0,
        sets: list[str] | tuple[str, ...] = (),
        world: str = "default",
    ) -> None:
        from cpd_viewer.synth.scanner import protocol, true_angle

        if n_fasteners < 1 or repeats < 1:
            raise DatasetError(f"--synth needs >= 1 fastener and >= 1 repeat, got {n_fasteners}x{repeats}")
        try:
            self.scanner_cfg, self.fastener_cfg = synth_configs(list(sets), scale, world)
        except (TypeError, ValueError) as err:
            raise DatasetError(str(err)) from err
        self.n_fasteners, self.repeats, self.seed, self.scale = n_fasteners, repeats, int(seed), float(scale)
        self.sets = tuple(sets)
        self.world = world
        self.pitch_mm = float(self.fastener_cfg.thread_pitch_mm)
        self.spec = {
            "format": "cpd_viewer.synth-virtual/1",
            "seed": self.seed,
            "scanner": asdict(self.scanner_cfg),
            "fastener": asdict(self.fastener_cfg),
            "synth_source": source_fingerprint("cpd_viewer.synth", "cpd_viewer.scan"),
        }
        self.spec_hash = hashlib.sha256(json.dumps(self.spec, sort_keys=True, default=list).encode()).hexdigest()[:16]
        self.items = []
        self._steps = {}
        for st in protocol(n_fasteners, repeats):
            item = ScanItem(
                scan_id=st.name,
                fastener=f"f{st.fastener_id:03d}",
                angle_deg=float(st.angle_deg),
                direction=st.direction,
                repeat=st.repeat,
                order=st.index,
                truth={"true_angle_deg": true_angle(self.seed, st, self.fastener_cfg)},
            )
            self.items.append(item)
            self._steps[st.name] = st

    def describe(self) -> dict[str, Any]:
        return {
            **super().describe(),
            "synth": f"{self.n_fasteners}x{self.repeats}",
            "seed": self.seed,
            "world": self.world,
            "scale": self.scale,
            "image_px": list(self.scanner_cfg.image_shape),
            "sets": list(self.sets),
            "spec_hash": self.spec_hash,
        }

    def index_key(self, item: ScanItem) -> str | None:
        return hashlib.sha256(f"synth|{self.spec_hash}|{item.scan_id}".encode()).hexdigest()

    def load(self, item: ScanItem) -> tuple[Any, str, dict[str, Any]]:
        from cpd_viewer.synth.scanner import fastener_rng, make_fastener, scan_step

        st = self._steps[item.scan_id]
        key = (self.spec_hash, st.fastener_id)
        fa = _FASTENER_CACHE.get(key)
        if fa is None:
            _FASTENER_CACHE.clear()  # one fastener at a time per worker
            fa = make_fastener(fastener_rng(self.seed, st.fastener_id), self.fastener_cfg, fastener_id=st.fastener_id)
            _FASTENER_CACHE[key] = fa
        s = scan_step(fa, st, self.seed, self.scanner_cfg)
        t = s.truth
        truth = {
            "true_angle_deg": t.true_angle_deg,
            "arch_gap_mm": t.arch_gap_mm,
            "bolt_travel_mm": t.bolt_travel_mm,
            "rod_radius_mm": t.rod_radius_mm,
            "noise_sigma_mm": t.noise_sigma_mm,
            "bolt_top_z_mm": t.bolt_top_z_template,
            "n_points": float(s.scan.n_points),
            SYNTH_TRUTH_KEY: t,
        }
        return s.scan, array_sha256(s.grid), truth


def open_dataset(
    path: str | None = None,
    *,
    synth: str | None = None,
    seed: int = 0,
    scale: float = 1.0,
    sets: list[str] | tuple[str, ...] = (),
    world: str = "default",
) -> Dataset:
    """The dataset a command line names: a path, or ``--synth NxR``.

    Raises:
        DatasetError: Neither or both given, or the dataset is unusable.
    """
    if (path is None) == (synth is None):
        raise DatasetError("give a DATASET path or --synth N_FASTENERS[xREPEATS], not both or neither")
    if synth is not None:
        n, r = parse_synth_spec(synth)
        try:
            return SynthDataset(n, r, seed=seed, scale=scale, sets=sets, world=world)
        except ValueError as err:
            raise DatasetError(str(err)) from err
    return FileDataset(path)  # type: ignore[arg-type]


__all__ = [
    "Dataset",
    "DatasetError",
    "FileDataset",
    "SYNTH_TRUTH_KEY",
    "ScanItem",
    "SynthDataset",
    "array_sha256",
    "open_dataset",
    "parse_synth_spec",
]
