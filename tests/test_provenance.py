"""Code fingerprints: a change of what the code computes changes them, layout and docs do not."""

from __future__ import annotations

import importlib
import sys
import textwrap

import pytest

from cpd_viewer.provenance import source_fingerprint

CODE = '''
"""A stage."""

K = 16
"""Neighbours."""


def f(x):
    """Double it."""
    # a comment
    return 2 * x
'''

REFORMATTED = '''
"""A stage, documented differently."""
K = 16


def f(x):  # another comment
    return (
        2 * x
    )
'''

CHANGED = CODE.replace("2 * x", "3 * x")


@pytest.fixture
def module(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(tmp_path))

    def write(text: str) -> str:
        (tmp_path / "fp_probe.py").write_text(textwrap.dedent(text))
        sys.modules.pop("fp_probe", None)
        importlib.invalidate_caches()
        return source_fingerprint("fp_probe")

    return write


def test_formatting_comments_and_docstrings_keep_the_fingerprint(module):
    assert module(CODE) == module(REFORMATTED)


def test_a_code_change_changes_it(module):
    assert module(CODE) != module(CHANGED)
    assert module(CODE) != module(CODE.replace("K = 16", "K = 17"))


def test_unparsable_source_is_hashed_as_text(module):
    assert module("def f(:\n") != module("def f(:\n  # x\n")


def test_an_unknown_module_is_an_error():
    with pytest.raises(ValueError, match="no module"):
        source_fingerprint("cpd_viewer_no_such_module")
