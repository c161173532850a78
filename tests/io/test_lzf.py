"""LZF decompression on hand-made streams (literals, overlapping and long back references, corrupt input)."""

from __future__ import annotations

import pytest

from cpd_viewer import io as cio


def test_lzf_decompress_known_streams():
    assert cio.lzf_decompress(b"\x02abc", 3) == b"abc"
    # literal 'ab', then a back reference of length 7 at distance 2 (overlapping: 'abababa')
    assert cio.lzf_decompress(b"\x01ab" + bytes([(5 << 5) | 0, 1]), 9) == b"ababababa"
    # long back reference: length 7 + 2 + 10 = 19 of the byte just written
    assert cio.lzf_decompress(b"\x00z" + bytes([7 << 5, 10, 0]), 20) == b"z" * 20
    for bad, n in [(b"\x05ab", 6), (b"\x00a" + bytes([1 << 5, 5]), 4), (b"\x02abc", 4), (b"\x02abc", 2)]:
        with pytest.raises(ValueError):
            cio.lzf_decompress(bad, n)
