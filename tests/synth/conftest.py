"""Shared synthetic scans (small, built once per session): the tests only read them."""

from __future__ import annotations

import numpy as np
import pytest

from cpd_viewer.synth import ScannerConfig, make_fastener, scan_fastener
from cpd_viewer.synth.scanner import fastener_rng

SMALL = ScannerConfig(scale=0.25)
"""320 x 256 pixels (0.9 mm pixels on the plate): fast."""

MEDIUM = ScannerConfig(scale=0.5)
"""640 x 512 pixels."""


@pytest.fixture(scope="session")
def fastener():
    return make_fastener(fastener_rng(7, 0), fastener_id=0)


@pytest.fixture(scope="session")
def medium_scan(fastener):
    """A 640 x 512 scan at 135 degrees, tightening."""
    return scan_fastener(fastener, 135, "tighten", np.random.default_rng(11), MEDIUM)
