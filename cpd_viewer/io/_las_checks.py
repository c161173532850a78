"""Checks of a LAS/LAZ file's own structure before laspy and the LAZ backend see it.

laspy reads ``offset_to_point_data`` bytes and every (E)VLR the header announces in one go, and the
LAZ backend (lazrs, Rust) sizes its chunk table, buffers and models from the LASzip VLR and the
chunk table: a lying field there makes them allocate gigabytes, loop over billions of records,
panic, or abort the whole process on a failed allocation (which no ``except`` can catch). So the
few fields they trust are checked here, with plain ``struct`` reads bounded by the file size.
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import IO

from cpd_viewer.io._common import FormatError

HEADER_MIN = 227
"""Bytes of a LAS 1.0-1.2 public header block (1.3: 235, 1.4: 375)."""
VLR_HEADER, EVLR_HEADER = 54, 60
"""Bytes of a VLR and of an EVLR header."""
VARIABLE_CHUNKS = 0xFFFFFFFF
"""LASzip chunk size meaning 'variable': the chunk table stores each chunk's point count."""


def check_header(path: Path, size: int) -> int | None:
    """Refuse a LAS header whose offsets and record counts the file cannot hold.

    Args:
        path: The ``.las``/``.laz`` file.
        size: Its size in bytes.

    Returns:
        The LASzip chunk size for compressed points (``VARIABLE_CHUNKS`` or a point count), else
        None (also when the header is too short or unsigned: laspy names that problem).

    Raises:
        FormatError: The point offset past the end, a header size out of range, more VLRs or EVLRs
            than the bytes can hold, an EVLR running past the end, or a LASzip VLR that does not
            describe the point record.
    """
    with open(path, "rb") as f:
        head = f.read(375)
        if len(head) < HEADER_MIN or head[:4] != b"LASF":
            return None  # laspy names what is wrong (no signature, short header)
        minor = head[25]
        header_size, data_offset, n_vlrs = struct.unpack_from("<HII", head, 94)
        if data_offset > size:
            raise FormatError(
                f"truncated: the header puts the points at byte {data_offset:,} but the file has {size:,} bytes"
            )
        if not HEADER_MIN <= header_size <= data_offset:
            raise FormatError(
                f"garbled LAS header: header size {header_size:,} "
                f"(at least {HEADER_MIN}, at most the point offset {data_offset:,})"
            )
        if n_vlrs * VLR_HEADER > data_offset - header_size:
            raise FormatError(
                f"garbled LAS header: {n_vlrs:,} VLRs cannot fit in the "
                f"{data_offset - header_size:,} bytes before the points"
            )
        chunk_size = None
        if head[104] & 0xC0:  # a compressed point format: the LASzip VLR must describe the record
            f.seek(header_size)
            record_length = struct.unpack_from("<H", head, 105)[0]
            chunk_size = _check_laszip_vlr(f.read(data_offset - header_size), n_vlrs, record_length)
        if minor >= 4 and header_size >= 247:
            _check_evlrs(f, size, *struct.unpack_from("<QI", head, 235))
    return chunk_size


def _check_evlrs(f: IO[bytes], size: int, start: int, count: int) -> None:
    if count == 0:
        return
    if start > size or count * EVLR_HEADER > size - start:
        raise FormatError(f"garbled LAS header: {count:,} EVLRs cannot start at byte {start:,} of a {size:,}-byte file")
    pos = start
    for _ in range(count):  # bounded: count * 60 <= size
        f.seek(pos + 20)
        raw = f.read(8)
        if len(raw) < 8:
            raise FormatError(f"truncated: an EVLR header at byte {pos:,} is cut off")
        (length,) = struct.unpack("<Q", raw)
        pos += EVLR_HEADER + length
        if pos > size:
            raise FormatError(f"truncated: an EVLR of {length:,} bytes ends past the end of the file")


def _check_laszip_vlr(vlrs: bytes, n_vlrs: int, record_length: int) -> int | None:
    """The LASzip VLR's chunk size, after checking that its items add up to the point record."""
    pos = 0
    for _ in range(n_vlrs):  # bounded: the caller checked n_vlrs * 54 against the bytes
        if pos + VLR_HEADER > len(vlrs):
            return None  # laspy names the short VLR
        user_id = vlrs[pos + 2 : pos + 18].rstrip(b"\0")
        record_id, length = struct.unpack_from("<HH", vlrs, pos + 18)
        data = vlrs[pos + VLR_HEADER : pos + VLR_HEADER + length]
        pos += VLR_HEADER + length
        if user_id != b"laszip encoded" or record_id != 22204:
            continue
        if len(data) < 34:
            raise FormatError(f"corrupt LAZ: the LASzip VLR has {len(data)} bytes (at least 34)")
        (chunk_size,) = struct.unpack_from("<I", data, 12)
        (n_items,) = struct.unpack_from("<H", data, 32)
        if n_items == 0 or len(data) < 34 + 6 * n_items:
            raise FormatError(f"corrupt LAZ: the LASzip VLR lists {n_items} items in {len(data)} bytes")
        total = sum(struct.unpack_from("<H", data, 34 + 6 * k + 2)[0] for k in range(n_items))
        if total != record_length:
            raise FormatError(
                f"corrupt LAZ: the LASzip items describe {total:,}-byte points "
                f"but the header's point records have {record_length:,} bytes"
            )
        if chunk_size == 0:
            raise FormatError("corrupt LAZ: the LASzip VLR gives a chunk size of 0 points")
        return chunk_size
    return None  # laspy reports the missing LASzip VLR


def check_chunk_table(path: Path, size: int, data_offset: int, n_points: int, chunk_size: int | None) -> None:
    """Refuse a LAZ chunk table whose chunk count the points and bytes cannot make.

    At ``data_offset`` an int64 gives the table's offset (-1: it is in the file's last 8 bytes);
    the table starts with uint32 version and uint32 chunk count. Every chunk but an empty last one
    holds at least one point and one byte, and with a fixed chunk size there are
    ``ceil(n_points / chunk_size)`` of them. An offset outside the file is left to the backend,
    which reports it.

    Raises:
        FormatError: The chunk count is impossible.
    """
    with open(path, "rb") as f:
        f.seek(data_offset)
        head = f.read(8)
        if len(head) < 8:
            return  # the backend reports the missing data
        (table,) = struct.unpack("<q", head)
        if table == -1 and size >= 8:
            f.seek(size - 8)
            (table,) = struct.unpack("<q", f.read(8))
        if not data_offset + 8 <= table <= size - 8:
            return
        f.seek(table)
        _, n_chunks = struct.unpack("<II", f.read(8))
    room = max(table - data_offset - 8, 0)
    if n_chunks > room + 1 or n_chunks > n_points + 1:  # +1: a writer may close with an empty chunk
        raise FormatError(
            f"corrupt LAZ: the chunk table lists {n_chunks:,} chunks for {n_points:,} points in {room:,} bytes"
        )
    if chunk_size is not None and chunk_size != VARIABLE_CHUNKS:
        expected = -(-n_points // chunk_size)
        if n_chunks not in (expected, expected + 1):
            raise FormatError(
                f"corrupt LAZ: {n_points:,} points in chunks of {chunk_size:,} make {expected:,} "
                f"chunks, but the chunk table lists {n_chunks:,}"
            )
