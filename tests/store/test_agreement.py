"""Several annotators: leases, conflicts, the review queue, agreement (against a hand-computed
quadratic-weighted kappa), golden scans, per-annotator statistics, the sequence check."""

from __future__ import annotations

import math
import threading

import pytest

from cpd_viewer.store import LabelStore, leases
from cpd_viewer.store import agreement as ag

from ._util import CFG, sha


def test_quadratic_weighted_kappa_hand_computed():
    # Rater A: 0 1 2 2, rater B: 0 1 1 2 on 3 states. Weights (i-j)^2/4.
    # Observed disagreement: one item (2, 1): 1/4 = 0.25.
    # Marginals A (1, 1, 2), B (1, 2, 1), N = 4; expected E_ij = A_i B_j / 4:
    #   sum w_ij E_ij = .25*.5 + 1*.25 + .25*.25 + .25*.25 + 1*.5 + .25*1 = 1.25
    # kappa = 1 - 0.25 / 1.25 = 0.8
    assert ag.quadratic_weighted_kappa([0, 1, 2, 2], [0, 1, 1, 2], n_states=3) == pytest.approx(0.8)
    assert ag.quadratic_weighted_kappa([0, 3, 6], [0, 3, 6]) == pytest.approx(1.0)
    assert math.isnan(ag.quadratic_weighted_kappa([], []))
    assert math.isnan(ag.quadratic_weighted_kappa([2, 2], [2, 2]))
    assert ag.quadratic_weighted_kappa([0, 6], [6, 0]) < 0
    with pytest.raises(ValueError):
        ag.quadratic_weighted_kappa([0, 7], [0, 1])


@pytest.fixture
def scans(store: LabelStore) -> list[int]:
    return [store.add_scan(f"scans/f{i // 7}_{i}.ply", sha(i), fastener_id=f"f{i // 7}") for i in range(14)]


def test_leases_two_clients_never_get_the_same_scan(store, scans):
    assert leases.claim(store, scans[0], "ana#1", now=100.0)
    assert not leases.claim(store, scans[0], "bo#2", now=101.0)  # held
    assert leases.claim(store, scans[0], "ana#1", now=150.0)  # renewed
    assert leases.holder_of(store, scans[0], now=200.0) == "ana#1"
    assert leases.claim(store, scans[0], "bo#2", now=150.0 + leases.DEFAULT_TTL_S + 1)  # expired
    assert leases.claim(store, scans[0], "ana#1", now=400.0, force=True)  # chosen by hand
    assert leases.claim_first(store, scans[:3], "bo#2", now=401.0) == scans[1]
    assert leases.held_by_others(store, "carl#3", now=402.0) == {scans[0]: "ana#1", scans[1]: "bo#2"}
    assert leases.release(store, "ana#1") == 1 and leases.holder_of(store, scans[0], now=403.0) is None


def test_leases_under_concurrent_claims(tmp_path, scans, store):
    got: dict[str, list[int]] = {}
    stores = [LabelStore(store.path) for _ in range(4)]  # one connection per browser thread

    def worker(i: int) -> None:
        mine = []
        for _ in range(3):
            sid = leases.claim_first(stores[i], [x for x in scans if x not in mine], f"client{i}")
            if sid is not None:
                mine.append(sid)
        got[f"client{i}"] = mine

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    served = [sid for v in got.values() for sid in v]
    assert len(served) == 12 and len(set(served)) == 12, got  # no scan served to two clients
    for s in stores:
        s.close()


def test_conflicts_review_queue_and_agreement(store, scans):
    s = scans
    # Three annotators; scans 0-3 doubly labelled.
    store.add_label(s[0], 90, "tighten", "ana", CFG)
    store.add_label(s[0], 90, "tighten", "bo", CFG)  # agree
    store.add_label(s[1], 45, "tighten", "ana", CFG)
    store.add_label(s[1], 135, "tighten", "bo", CFG)  # 2 states apart
    store.add_label(s[2], 180, "loosen", "ana", CFG)
    store.add_label(s[2], 225, "loosen", "carl", CFG)  # 1 state apart
    ev = store.add_label(s[3], 0, "tighten", "bo", CFG)
    assert store.undo_label(s[3], "bo", expected_event_id=ev) is not None  # bo retracted it ...
    store.add_label(s[3], 270, "tighten", "carl", CFG)  # ... so carl's label is no conflict
    store.add_label(s[4], 270, "tighten", "ana", CFG)
    cs = ag.conflicts(store)
    assert [c.scan_id for c in cs] == [s[1], s[2]]  # largest disagreement first
    assert cs[0].spread_states == 2 and cs[0].describe() == "ana 45° tighten, bo 135° tighten"
    assert ag.other_label(store, s[1], "ana") == {"bo": (135, "tighten")}
    # Pairs (states): s0 (2, 2) ana-bo; s1 (1, 3) ana-bo; s2 (4, 5) ana-carl.
    rep = ag.agreement(store)
    assert rep.n_scans == 3 and rep.n_pairs == 3
    assert rep.kappa == pytest.approx(ag.quadratic_weighted_kappa([2, 1, 4], [2, 3, 5]))
    assert rep.exact == pytest.approx(1 / 3)
    assert rep.pairwise[("ana", "bo")][0] == 2
    # Golden: s4 known at 225 (ana said 270), s0 known at 90.
    ag.plant_golden(store, s[4], 225, "tighten")
    ag.plant_golden(store, s[0], 90)
    assert ag.review_queue(store) == [s[1], s[2], s[4]]
    stats = {a.annotator: a for a in ag.annotator_stats(store)}
    assert set(stats) == {"ana", "bo", "carl"}
    assert stats["ana"].labels == 4 and stats["ana"].scans == 4 and stats["ana"].shared_scans == 3
    assert stats["bo"].retracts == 1 and stats["bo"].scans == 2
    assert stats["ana"].golden_scans == 2 and stats["ana"].golden_exact == pytest.approx(0.5)
    assert stats["ana"].kappa_others == pytest.approx(ag.quadratic_weighted_kappa([2, 1, 4], [2, 3, 5]))
    with pytest.raises(ValueError):
        ag.plant_golden(store, s[5], 100)


def test_sequence_check(store, scans):
    s = scans
    # Fastener f0 (scans 0..6 in capture order): tighten 0, 45, 45, 0 (down), 90 (jump 2), then loosen 90 -> 135 (up).
    for i, (a, d) in enumerate(
        [
            (0, "tighten"),
            (45, "tighten"),
            (45, "tighten"),
            (0, "tighten"),
            (90, "tighten"),
            (90, "loosen"),
            (135, "loosen"),
        ]
    ):
        store.add_label(s[i], a, d, "ana", CFG)
    # Fastener f1: a clean sequence.
    for i, a in zip(range(7, 14), (0, 0, 45, 90, 135, 180, 225), strict=True):
        store.add_label(s[i], a, "tighten", "ana", CFG)
    issues = ag.sequence_check(store)
    assert [(i.fastener_id, i.scan_id, i.kind) for i in issues] == [
        ("f0", s[3], "down while tightening"),
        ("f0", s[4], "jump"),
        ("f0", s[6], "up while loosening"),
    ]
    assert issues[1].previous_scan_id == s[3] and "2 states apart" in issues[1].detail
    assert ag.sequence_check(store, max_jump_states=3)[1].kind == "up while loosening"


def test_likely_direction_label_then_import_record_then_the_fasteners_nearest_label(store: LabelStore):
    a = [store.add_scan(f"f1_{i}.pcd", sha(f"ld{i}"), fastener_id="f1") for i in range(5)]
    lone = store.add_scan("lone.pcd", sha("lone"))
    rec = store.add_scan("rec.pcd", sha("rec"), fastener_id="f1", meta={"direction": "loosen"})
    assert ag.likely_direction(store, a[2]) is None  # nothing labelled on f1 yet
    assert ag.likely_direction(store, lone) is None and ag.likely_direction(store, 999) is None
    store.add_label(a[0], 0, "tighten", "ann", CFG)
    store.add_label(a[4], 90, "loosen", "ann", CFG)
    assert ag.likely_direction(store, a[1]) == ("tighten", f"#{a[0]} of the same fastener")
    assert ag.likely_direction(store, a[3]) == ("loosen", f"#{a[4]} of the same fastener")
    store.add_label(a[3], 135, "loosen", "ann", CFG)
    # a[3] (loosen) is now the nearest labelled scan of a[2]
    assert ag.likely_direction(store, a[2]) == ("loosen", f"#{a[3]} of the same fastener")
    store.add_label(a[1], 45, "tighten", "ann", CFG)
    # equally near a[1] and a[3]: the one before it in the sequence wins
    assert ag.likely_direction(store, a[2]) == ("tighten", f"#{a[1]} of the same fastener")
    assert ag.likely_direction(store, a[3]) == ("loosen", "its label")
    assert ag.likely_direction(store, rec) == ("loosen", "recorded at import")
