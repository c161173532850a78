"""Shared synthetic scans for the evaluation tests: two fasteners through the tightening states.

Scale 0.25 (320 x 256 px) keeps a scan + pipeline run below a second. The registration RMSE
limit is raised to 2 mm because the rigid template includes the bolt head, which sinks up to
2.25 mm with the angle (see docs/results/README.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from cpd_viewer.config import PipelineConfig, config_with

EVAL_SETS = ["registration.max_rmse_mm=2.0", "features.p=500"]
SCALE = 0.25


def eval_config() -> PipelineConfig:
    return config_with(PipelineConfig(), EVAL_SETS)


@dataclass
class ScanRun:
    name: str
    fastener: int
    angle_deg: int
    direction: str
    truth: object
    result: object
    scan: object


@pytest.fixture(scope="session")
def template():
    from cpd_viewer.template import load_template

    return load_template()


@pytest.fixture(scope="session")
def tightening_runs(template) -> list[ScanRun]:
    """Fasteners 0 and 1: the 7 tightening states and the final 0-degree loosening scan."""
    from cpd_viewer.pipeline import run_pipeline
    from cpd_viewer.synth import FastenerConfig, ScannerConfig, make_fastener, protocol, scan_step
    from cpd_viewer.synth.scanner import fastener_rng

    cfg = eval_config()
    runs = []
    for f in range(2):
        fa = make_fastener(fastener_rng(0, f), FastenerConfig(), fastener_id=f)
        steps = [s for s in protocol(f + 1, 1) if s.fastener_id == f]
        for st in steps[:7] + [steps[13]]:
            s = scan_step(fa, st, 0, ScannerConfig(scale=SCALE))
            runs.append(
                ScanRun(st.name, f, st.angle_deg, st.direction, s.truth, run_pipeline(s.scan, template, cfg), s.scan)
            )
    return runs
