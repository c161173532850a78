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
