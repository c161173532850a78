"""Shared fixtures: the real-data folder beside the repository, a seeded rng, the template."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent
REALDATA = Path(os.environ.get("CPD_VIEWER_SHARED", REPO.parent / "shared")) / "realdata"
"""../shared/realdata beside the clone (as CI has it), or $CPD_VIEWER_SHARED/realdata."""


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def realdata() -> Path:
    if not REALDATA.is_dir():
        pytest.skip(f"{REALDATA} not found (CI copies ../shared beside the clone; or set CPD_VIEWER_SHARED)")
    return REALDATA


_FAMILY_TEMPLATES: dict[str, object] = {}


def family_template(world_name: str, scale: float = 0.5):
    """The synthetic template of a world's fastener family (built once per session)."""
    from cpd_viewer.synth.template_spec import scanner_for_template, synth_template
    from cpd_viewer.synth.worlds import world

    w = world(world_name)
    key = f"{w.family}|{w.scanner.standoff_mm}|{w.scanner.projector_baseline_mm}|{scale}"
    if key not in _FAMILY_TEMPLATES:
        _FAMILY_TEMPLATES[key] = synth_template(
            w.fastener, name=w.family, scale=scale, **scanner_for_template(w.scanner)
        )
    return _FAMILY_TEMPLATES[key]
