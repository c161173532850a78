"""Several annotators: each one's labels, conflicts, the review queue, per-annotator statistics,
inter-annotator agreement (quadratic-weighted kappa on the ordinal states), agreement with planted
golden scans, and the consistency check along each fastener's sequence.

Reads the append-only label history (an annotator's label of a scan is their latest label event
that was not retracted) and the ``golden_scans`` table (schema v3). No GUI.
"""

from __future__ import annotations

import itertools
import json
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from cpd_viewer.store._sqlite import utc_now
from cpd_viewer.store.labels import LabelStore
from cpd_viewer.store.schema import ANGLES_DEG, DIRECTIONS

N_STATES = len(ANGLES_DEG)


def state_of(angle_deg: int) -> int:
    """State index 0..6 of a labelled angle (the hotkey that labels it)."""
    return ANGLES_DEG.index(int(angle_deg))


def quadratic_weighted_kappa(a: Sequence[int], b: Sequence[int], n_states: int = N_STATES) -> float:
    """Cohen's kappa with quadratic weights between two raters' ordinal states.

    Args:
        a: States 0..n_states-1 given by the first rater, one per item.
        b: The second rater's states for the same items.
        n_states: Number of ordinal states.

    Returns:
        1 for perfect agreement, 0 for chance, below 0 for worse than chance; NaN when it is
        undefined (no items, or both raters used one and the same state throughout).
    """
    a_ = np.asarray(a, dtype=np.int64)
    b_ = np.asarray(b, dtype=np.int64)
    if a_.shape != b_.shape:
        raise ValueError(f"a and b must have the same length, got {a_.shape} and {b_.shape}")
    if a_.size == 0:
        return float("nan")
    if a_.min() < 0 or b_.min() < 0 or a_.max() >= n_states or b_.max() >= n_states:
        raise ValueError(f"states must be in 0..{n_states - 1}")
    observed = np.zeros((n_states, n_states))
    np.add.at(observed, (a_, b_), 1.0)
    i, j = np.indices((n_states, n_states))
    w = (i - j) ** 2 / (n_states - 1) ** 2
    expected = np.outer(observed.sum(1), observed.sum(0)) / a_.size
    den = float((w * expected).sum())
    if den == 0.0:
        return float("nan")
    return 1.0 - float((w * observed).sum()) / den


def annotator_labels(store: LabelStore) -> dict[int, dict[str, tuple[int, str]]]:
    """scan id -> annotator -> (angle_deg, direction) of that annotator's current label."""
    out: dict[int, dict[str, tuple[int, str]]] = defaultdict(dict)
    with store.transaction() as db:
        rows = db.execute(
            "SELECT e.scan_id, e.annotator, e.angle_deg, e.direction FROM label_events e WHERE e.kind = 'label' "
            "AND NOT EXISTS (SELECT 1 FROM label_events r WHERE r.kind = 'retract' AND r.retracts = e.id) ORDER BY e.id"
        )
        for sid, who, angle, direction in rows:
            out[int(sid)][who] = (int(angle), direction)
    return dict(out)


@dataclass(frozen=True)
class Conflict:
    """A scan whose annotators' labels disagree."""

    scan_id: int
    labels: dict[str, tuple[int, str]]
    """annotator -> (angle_deg, direction)."""

    @property
    def spread_states(self) -> int:
        """Largest difference between two annotators' states."""
        s = [state_of(a) for a, _ in self.labels.values()]
        return max(s) - min(s)

    def describe(self) -> str:
        """``"ana 90° tighten, bo 135° tighten"``."""
        return ", ".join(f"{who} {a}° {d}" for who, (a, d) in sorted(self.labels.items()))


def conflicts(store: LabelStore, scan_id: int | None = None) -> list[Conflict]:
    """Scans labelled by several annotators with different angles or directions (the review
    queue), largest disagreement first; only ``scan_id`` when given."""
    out = []
    for sid, labels in annotator_labels(store).items():
        if scan_id is not None and sid != scan_id:
            continue
        if len(labels) >= 2 and len(set(labels.values())) > 1:
            out.append(Conflict(sid, dict(labels)))
    out.sort(key=lambda c: (-c.spread_states, c.scan_id))
    return out


def review_queue(store: LabelStore) -> list[int]:
    """Scan ids to review: annotators disagree (largest disagreement first), then labels that
    contradict a planted golden scan."""
    ids = [c.scan_id for c in conflicts(store)]
    gold = golden(store)
    for sid, labels in sorted(annotator_labels(store).items()):
        g = gold.get(sid)
        if g is not None and sid not in ids and any(a != g[0] for a, _ in labels.values()):
            ids.append(sid)
    return ids


def annotator_labels_of(store: LabelStore, scan_id: int) -> dict[str, tuple[int, str]]:
    """annotator -> (angle_deg, direction) of each annotator's current label of one scan."""
    out: dict[str, tuple[int, str]] = {}
    with store.transaction() as db:
        for who, angle, direction in db.execute(
            "SELECT e.annotator, e.angle_deg, e.direction FROM label_events e WHERE e.scan_id = ? AND e.kind = 'label' "
            "AND NOT EXISTS (SELECT 1 FROM label_events r WHERE r.kind = 'retract' AND r.retracts = e.id) "
            "ORDER BY e.id",
            (int(scan_id),),
        ):
            out[who] = (int(angle), direction)
    return out


def other_label(store: LabelStore, scan_id: int, annotator: str) -> dict[str, tuple[int, str]]:
    """The current labels of the scan by annotators other than ``annotator``."""
    return {w: v for w, v in annotator_labels_of(store, scan_id).items() if w != annotator}


# -- golden scans ------------------------------------------------------------------------------
def plant_golden(store: LabelStore, scan_id: int, angle_deg: int, direction: str | None = None) -> None:
    """Mark a scan as golden: its state is known (annotators are checked against it)."""
    if int(angle_deg) not in ANGLES_DEG:
        raise ValueError(f"angle_deg must be one of {ANGLES_DEG}, got {angle_deg}")
    with store.transaction() as db:
        db.execute(
            "INSERT INTO golden_scans (scan_id, angle_deg, direction, created_at) VALUES (?, ?, ?, ?) "
            "ON CONFLICT (scan_id) DO UPDATE SET angle_deg = excluded.angle_deg, direction = excluded.direction",
            (int(scan_id), int(angle_deg), direction, utc_now()),
        )


def golden(store: LabelStore) -> dict[int, tuple[int, str | None]]:
    """scan id -> (angle_deg, direction) of every golden scan."""
    with store.transaction() as db:
        return {
            int(r[0]): (int(r[1]), r[2]) for r in db.execute("SELECT scan_id, angle_deg, direction FROM golden_scans")
        }


# -- statistics ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class AnnotatorStats:
    """One annotator's work and how well it agrees."""

    annotator: str
    labels: int
    """Label events written (corrections included)."""
    scans: int
    """Scans with a current label by this annotator."""
    retracts: int
    unsure: int
    """Unsure flags raised."""
    shared_scans: int
    """Scans also labelled by someone else."""
    kappa_others: float
    """Quadratic-weighted kappa against the other annotators on the shared scans (NaN: none)."""
    golden_scans: int
    golden_exact: float
    """Fraction of golden scans labelled with the known state (NaN: none labelled)."""
    kappa_golden: float


@dataclass(frozen=True)
class AgreementReport:
    """Inter-annotator agreement over the doubly-labelled scans."""

    n_scans: int
    """Scans labelled by two or more annotators."""
    n_pairs: int
    """Annotator pairs compared (one per pair of annotators per scan)."""
    kappa: float
    """Quadratic-weighted kappa over every pair (NaN: fewer than one pair or no spread)."""
    exact: float
    """Fraction of pairs in the same state."""
    pairwise: dict[tuple[str, str], tuple[int, float]] = field(default_factory=dict)
    """(annotator a, annotator b) -> (shared scans, kappa)."""


def _pairs(labels: dict[int, dict[str, tuple[int, str]]]) -> tuple[list[int], list[int], dict]:
    a, b = [], []
    per: dict[tuple[str, str], tuple[list[int], list[int]]] = defaultdict(lambda: ([], []))
    for _sid, by in sorted(labels.items()):
        for (w1, (a1, _)), (w2, (a2, _)) in itertools.combinations(sorted(by.items()), 2):
            a.append(state_of(a1))
            b.append(state_of(a2))
            per[(w1, w2)][0].append(state_of(a1))
            per[(w1, w2)][1].append(state_of(a2))
    return a, b, per


def agreement(store: LabelStore) -> AgreementReport:
    """Quadratic-weighted kappa between annotators on every scan two or more of them labelled."""
    multi = {sid: by for sid, by in annotator_labels(store).items() if len(by) >= 2}
    a, b, per = _pairs(multi)
    exact = float(np.mean(np.asarray(a) == np.asarray(b))) if a else float("nan")
    pairwise = {k: (len(x), quadratic_weighted_kappa(x, y)) for k, (x, y) in per.items()}
    return AgreementReport(len(multi), len(a), quadratic_weighted_kappa(a, b), exact, pairwise)


def annotator_stats(store: LabelStore) -> list[AnnotatorStats]:
    """Per-annotator counts, agreement with the others and with the golden scans (by name)."""
    labels = annotator_labels(store)
    gold = golden(store)
    with store.transaction() as db:
        ev = {(w, k): n for w, k, n in db.execute("SELECT annotator, kind, COUNT(*) FROM label_events GROUP BY 1, 2")}
        unsure = dict(
            db.execute("SELECT annotator, COUNT(*) FROM flag_events WHERE flag = 'unsure' GROUP BY 1").fetchall()
        )
    names = sorted({w for w, _ in ev} | {w for by in labels.values() for w in by})
    out = []
    for who in names:
        mine = {sid: by[who] for sid, by in labels.items() if who in by}
        xa, xb = [], []
        shared = 0
        for sid, (angle, _d) in mine.items():
            others = [v for w, v in labels[sid].items() if w != who]
            shared += bool(others)
            for oa, _od in others:
                xa.append(state_of(angle))
                xb.append(state_of(oa))
        ga = [state_of(angle) for sid, (angle, _d) in mine.items() if sid in gold]
        gb = [state_of(gold[sid][0]) for sid in mine if sid in gold]
        out.append(
            AnnotatorStats(
                who,
                ev.get((who, "label"), 0),
                len(mine),
                ev.get((who, "retract"), 0),
                int(unsure.get(who, 0)),
                shared,
                quadratic_weighted_kappa(xa, xb),
                len(ga),
                float(np.mean(np.asarray(ga) == np.asarray(gb))) if ga else float("nan"),
                quadratic_weighted_kappa(ga, gb),
            )
        )
    return out


# -- the sequence check ----------------------------------------------------------------------------
@dataclass(frozen=True)
class SequenceIssue:
    """Two consecutive labelled scans of one fastener that cannot both be right."""

    fastener_id: str
    scan_id: int
    previous_scan_id: int
    kind: str
    """``"down while tightening"``, ``"up while loosening"`` or ``"jump"``."""
    detail: str


def _sequence_key(scan_id: int, meta: dict) -> float:
    """A scan's place in its fastener's capture sequence: ``meta["sequence"]`` when present, else
    its id (import order)."""
    seq = meta.get("sequence")
    return float(seq) if isinstance(seq, (int, float)) else float(scan_id)


def sequence_check(store: LabelStore, *, max_jump_states: int = 2) -> list[SequenceIssue]:
    """Check each fastener's labels along its capture sequence (scan id order, or the scans'
    ``meta["sequence"]`` when present).

    Tightening never goes down, loosening never goes up (both scans labelled with that
    direction), and consecutive scans more than ``max_jump_states - 1`` states apart are a jump.

    Returns:
        The issues, by fastener then sequence.
    """
    with store.transaction() as db:
        rows = db.execute(
            "SELECT s.id, s.fastener_id, s.meta, c.angle_deg, c.direction FROM scans s "
            "JOIN current_labels c ON c.scan_id = s.id WHERE s.fastener_id IS NOT NULL"
        ).fetchall()
    by: dict[str, list[tuple[float, int, int, str]]] = defaultdict(list)
    for sid, fid, meta, angle, direction in rows:
        by[str(fid)].append(
            (_sequence_key(int(sid), json.loads(meta) if meta else {}), int(sid), int(angle), direction)
        )
    issues = []
    for fid in sorted(by):
        seq = sorted(by[fid])
        for (_, p_id, p_a, p_d), (_, s_id, s_a, s_d) in itertools.pairwise(seq):
            ds = state_of(s_a) - state_of(p_a)
            if abs(ds) >= max_jump_states:
                issues.append(
                    SequenceIssue(fid, s_id, p_id, "jump", f"#{p_id} {p_a}° -> #{s_id} {s_a}°: {abs(ds)} states apart")
                )
            elif p_d == s_d == "tighten" and ds < 0:
                issues.append(
                    SequenceIssue(fid, s_id, p_id, "down while tightening", f"#{p_id} {p_a}° -> #{s_id} {s_a}°")
                )
            elif p_d == s_d == "loosen" and ds > 0:
                issues.append(SequenceIssue(fid, s_id, p_id, "up while loosening", f"#{p_id} {p_a}° -> #{s_id} {s_a}°"))
    return issues


def likely_direction(store: LabelStore, scan_id: int) -> tuple[str, str] | None:
    """The direction (tighten / loosen) a new label of ``scan_id`` most likely has, and why.

    The direction cannot be seen in a scan; it comes from the capture procedure. In order: the
    scan's current label; the direction recorded at import (a manifest's ``direction`` column,
    kept as ``meta["direction"]`` or ``meta["true_direction"]``); the label of the same
    fastener's nearest labelled scan along the capture sequence (the one before it first).

    Returns:
        ``(direction, reason)``, or None when nothing says.
    """
    cur = store.current_label(scan_id)
    if cur is not None:
        return cur.direction, "its label"
    scan = store.get_scan(scan_id)
    if scan is None:
        return None
    for key in ("direction", "true_direction"):
        d = scan.meta.get(key)
        if d in DIRECTIONS:
            return str(d), "recorded at import"
    if scan.fastener_id is None:
        return None
    with store.transaction() as db:
        rows = db.execute(
            "SELECT s.id, s.meta, c.direction FROM scans s JOIN current_labels c ON c.scan_id = s.id "
            "WHERE s.fastener_id = ? AND s.id != ?",
            (scan.fastener_id, int(scan_id)),
        ).fetchall()
    if not rows:
        return None

    here = _sequence_key(int(scan_id), scan.meta)
    keyed = [(_sequence_key(int(sid), json.loads(meta) if meta else {}), int(sid), d) for sid, meta, d in rows]
    _, best, direction = min(keyed, key=lambda r: (abs(r[0] - here), r[0] > here))
    return str(direction), f"#{best} of the same fastener"


__all__ = [
    "AgreementReport",
    "AnnotatorStats",
    "Conflict",
    "SequenceIssue",
    "agreement",
    "annotator_labels",
    "annotator_labels_of",
    "annotator_stats",
    "conflicts",
    "golden",
    "likely_direction",
    "other_label",
    "plant_golden",
    "quadratic_weighted_kappa",
    "review_queue",
    "sequence_check",
    "state_of",
]
