"""The compute core imports no viser and no torch (checked in a fresh interpreter)."""

from __future__ import annotations


def test_core_imports_no_viser_or_torch():
    import subprocess
    import sys

    code = (
        "import sys, cpd_viewer.core, cpd_viewer.pipeline, cpd_viewer.synth, cpd_viewer.descriptors, "
        "cpd_viewer.featuresets; "
        "bad = {'viser', 'torch'} & set(sys.modules); assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
