"""Fixtures of the store tests: a fresh store, a small labelled workspace, child processes."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from cpd_viewer.store import LabelStore

from ._util import CFG, Child, sha


@pytest.fixture
def store(tmp_path: Path) -> Iterator[LabelStore]:
    s = LabelStore(tmp_path / "cpd_viewer.sqlite")
    yield s
    s.close()


@dataclass
class Small:
    """Eight scans of four fasteners; ids s[0]..s[7]; model v1 active with predictions.

    scan  label            prediction (angle, std)  flags          stage (CFG)
    s0    90 tighten       95, 3                    -              ok
    s1    180 loosen       100, 10   (disagree 80)  unsure         ok
    s2    270 tighten      268, 20                  bad_scan       ok
    s3    0 loosen         50, 10    (disagree 50)  -              failed: crop
    s4    -                120, 30                  -              -
    s5    -                200, 5                   unsure         failed: registration
    s6    45 tighten       -                        -              -
    s7    -                10, 10                   -              -
    """

    store: LabelStore
    s: list[int]


@pytest.fixture
def small(store: LabelStore) -> Small:
    s = [store.add_scan(f"scans/f{i // 2}_{i}.pcd", sha(i), fastener_id=f"f{i // 2}", fastener_type="WJ-8",
                        units="mm", n_points=1000 + i, source="fixture", meta={"true_angle_deg": 45.0 * i})
         for i in range(8)]  # fmt: skip
    for i, (a, d) in {0: (90, "tighten"), 1: (180, "loosen"), 2: (270, "tighten"), 3: (0, "loosen"),
                      6: (45, "tighten")}.items():  # fmt: skip
        store.add_label(s[i], a, d, "ann", CFG)
    v = store.register_model(config_hash=CFG, trainer="lm", n_labels=5, metrics={"rmse_deg": 9.5}, activate=True)
    store.put_predictions(v, [(s[0], 95, 3), (s[1], 100, 10), (s[2], 268, 20), (s[3], 50, 10), (s[4], 120, 30),
                              (s[5], 200, 5), (s[7], 10, 10)])  # fmt: skip
    store.add_flag(s[1], "unsure", "ann")
    store.add_flag(s[2], "bad_scan", "ann", "half the clip occluded")
    store.add_flag(s[5], "unsure", "ann")
    store.put_stage_statuses(CFG, [(s[0], True, None, None), (s[1], True, None, None), (s[2], True, None, None),
                                   (s[3], False, "crop", "41 rod points < 500")])  # fmt: skip
    store.put_stage_status(s[5], CFG, ok=False, failed_stage="registration", message="fitness 0.2 < 0.5")
    return Small(store, s)


@pytest.fixture
def child() -> Iterator[type[Child]]:
    started: list[Child] = []

    class Tracked(Child):
        def __init__(self, *args: object) -> None:
            super().__init__(*args)
            started.append(self)

    yield Tracked
    for c in started:  # only the processes this test started
        if c.proc.poll() is None:
            c.proc.kill()
            c.proc.wait()
