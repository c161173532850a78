"""LZF decompression (liblzf's format), as PCL's ``DATA binary_compressed`` PCD files use it.

Pure Python over a ``memoryview``: a corrupt stream raises ``ValueError`` and never writes past
the expected output size.
"""

from __future__ import annotations

__all__ = ["lzf_decompress"]


def lzf_decompress(data: bytes, out_len: int) -> bytes:
    """Decompress an LZF block (liblzf format, as PCL's ``binary_compressed`` uses).

    Args:
        data: The compressed bytes.
        out_len: The exact decompressed size (PCL stores it before the data).

    Returns:
        ``out_len`` bytes.

    Raises:
        ValueError: If the data is corrupt (a back reference before the start, a literal run
            past the end of the input, or a decompressed size other than ``out_len``).
    """
    out = bytearray(out_len)
    mo = memoryview(out)  # a memoryview never resizes: a copy that overruns raises ValueError
    md = memoryview(data)
    ip = op = 0
    n_in = len(data)
    try:
        while ip < n_in:
            ctrl = data[ip]
            ip += 1
            if ctrl < 32:  # literal run of ctrl + 1 bytes
                ctrl += 1
                if ip + ctrl > n_in:
                    raise ValueError(f"literal run past the end of the input at byte {ip - 1}")
                mo[op : op + ctrl] = md[ip : ip + ctrl]
                op += ctrl
                ip += ctrl
            else:  # back reference: 3-bit length (+1 byte when 7), 13-bit distance
                ln = (ctrl >> 5) + 2
                if ln == 9:
                    ln += data[ip]
                    ip += 1
                ref = op - ((ctrl & 0x1F) << 8) - data[ip] - 1
                ip += 1
                if ref < 0:
                    raise ValueError(f"back reference before the start of the output (input byte {ip})")
                if ref + ln <= op:
                    mo[op : op + ln] = mo[ref : ref + ln]
                else:  # overlapping copy: a pattern of period op - ref, repeated
                    mo[op : op + ln] = (out[ref:op] * (ln // (op - ref) + 1))[:ln]
                op += ln
    except IndexError:
        raise ValueError("back reference past the end of the input") from None
    except ValueError as err:
        if "memoryview" in str(err) or "structure" in str(err):
            raise ValueError(f"decompresses to more than the expected {out_len:,} bytes") from None
        raise
    if op != out_len:
        raise ValueError(f"decompressed {op:,} bytes, expected {out_len:,}")
    return bytes(out)
