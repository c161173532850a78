"""Seed files of every format ``load_scan`` reads and deterministic mutations of them (the fuzz test).

A seed is ``(name, suffix, bytes)``: written with cpd_viewer's own writers, by laspy/Open3D, by hand
(big-endian PLY, text with headers), or copied from ``../shared/realdata``. A mutation is a
function ``(blob, Layout, random.Random) -> (bytes, description)``: byte-level damage (truncate,
flip bits, overwrite, insert, delete, duplicate, zero length) and format-aware damage (header
numbers and words swapped for evil values, header lines deleted/duplicated/swapped/inserted, NaN
and huge float payloads in binary bodies, evil tokens in text bodies, fields of the LAS header,
the LASzip VLR and chunk table, and the ZIP headers).

Seeds are deterministic (writer timestamps in ZIP and LAS headers are fixed), so a case name such as
``npz_017`` means the same bytes on every machine and every day.
"""

from __future__ import annotations

import random
import re
import struct
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cpd_viewer import io as cio


@dataclass(frozen=True)
class Layout:
    """Where a seed's header ends and its body starts (byte offsets), and what kind of body it has."""

    header_end: int
    body: str  # 'binary' | 'text' | 'zip' | 'las'


EVIL_NUMBERS = [b"0", b"-1", b"1", b"2", b"3", b"7", b"255", b"65535", b"2147483647", b"2147483648",
                b"4294967295", b"4294967296", b"9223372036854775807", b"18446744073709551616",
                b"1000000000000", b"1" + b"0" * 30, b"1e9", b"nan", b"abc", b"", b"-0", b"0x10", b"3.5",
                b"99999999999999999999999999999999999999999"]  # fmt: skip
EVIL_WORDS = [b"float", b"double", b"uchar", b"char", b"int", b"uint", b"short", b"list", b"float16", b"int64",
              b"F", b"U", b"I", b"X", b"ascii", b"binary", b"binary_compressed", b"binary_big_endian",
              b"binary_little_endian", b"vertex", b"face", b"x", b"y", b"z", b"rgb", b"rgba", b"_",
              b"end_header", b"DATA", b"POINTS", b"WIDTH", b"HEIGHT", b"COUNT", b"SIZE", b"TYPE", b"FIELDS",
              b"property", b"element", b"format", b"nan", b"True", b"False", b"None",
              b"'<f4'", b"'>f8'", b"'<i2'", b"'|u1'", b"'|b1'", b"'<c16'", b"'<U8'", b"'|O'", b"'|V12'",
              b"'<M8[s]'", b"[('x', '<f4')]", b"()", b"(0,)", b"(-1, 3)", b"(3,)", b"(2, 2, 2, 3)"]  # fmt: skip
EVIL_TOKENS = [b"nan", b"NaN", b"inf", b"-inf", b"1e309", b"-1e309", b"1e308", b"-1.7976931348623157e308",
               b"1e-320", b"0x1p3", b"1_000", "\u0661\u0662".encode(), "\u221e".encode(), b"", b"--1", b"1e",
               b".", b"+", b"9" * 400, b"1,5", b"\xff\xfe", b"\x00", b"#", b"//X"]  # fmt: skip
FLOAT_PAYLOADS = [struct.pack("<f", v) for v in (float("nan"), float("inf"), -float("inf"), 3.4e38, 1e-45)] + [
    struct.pack("<d", v) for v in (float("nan"), float("inf"), 1.7e308, -1.7e308, 5e-324)
] + [b"\x7f\xc0\x00\x00", b"\xff\xff\xff\xff", b"\x00\x00\x80\x7f"]  # fmt: skip
LAS_FIELDS = [(24, "B"), (25, "B"), (94, "<H"), (96, "<I"), (100, "<I"), (104, "B"), (105, "<H"), (107, "<I"),
              (131, "<d"), (139, "<d"), (147, "<d"), (155, "<d"), (179, "<d"), (187, "<d")]  # fmt: skip
"""(offset, struct format) of LAS 1.2 header fields: version, header size, offset to points, VLR
count, point format, record length, point count, scales, offsets, max/min x."""


# ----------------------------------------------------------------------------------------------
# seeds
# ----------------------------------------------------------------------------------------------


def _layout(suffix: str, blob: bytes) -> Layout:
    if suffix == ".ply":
        i = blob.find(b"end_header")
        return Layout(blob.index(b"\n", i) + 1 if i >= 0 else len(blob), "binary" if b"binary" in blob[:i] else "text")
    if suffix == ".pcd":
        m = re.search(rb"^DATA ([a-z_]+)\r?\n", blob, re.M)
        assert m is not None
        return Layout(m.end(), "text" if m.group(1) == b"ascii" else "binary")
    if suffix == ".npy":
        return Layout(blob.index(b"\n") + 1, "binary")
    if suffix == ".npz":
        return Layout(len(blob), "zip")
    if suffix in (".las", ".laz"):
        return Layout(struct.unpack_from("<I", blob, 96)[0], "las")
    return Layout(blob.index(b"\n") + 1 if b"\n" in blob else 0, "text")


def _big_endian_ply() -> bytes:
    dtype = [("x", ">i2"), ("y", ">i2"), ("z", ">i2"), ("red", ">f4"), ("green", ">f4"), ("blue", ">f4")]
    v = np.array([(1, -2, 3, 1.0, 0.5, 0.0), (400, 500, -600, 0.0, 1.0, 0.25), (7, 8, 9, 0.1, 0.2, 0.3)], dtype=dtype)
    cam = np.array([(7.0,)], dtype=[("f", ">f8")])
    header = (
        "ply\nformat binary_big_endian 1.0\ncomment hand-made\nelement camera 1\nproperty double f\n"
        "element vertex 3\nproperty short x\nproperty short y\nproperty short z\nproperty float red\n"
        "property float green\nproperty float blue\nelement face 0\nproperty list uchar int vertex_indices\n"
        "end_header\n"
    )
    return header.encode() + cam.tobytes() + v.tobytes()


def build_seeds(tmp: Path, realdata: Path | None) -> list[tuple[str, str, bytes, Layout]]:
    """Every seed file, written under ``tmp``: ``(name, suffix, bytes, layout)``."""
    rng = np.random.default_rng(7)
    pts = rng.uniform(-150, 150, (40, 3)) + (0, 0, 600)
    cols = rng.integers(0, 256, (40, 3), dtype=np.uint8)
    inten = rng.uniform(0, 4000, 40).astype(np.float32)
    grid = rng.uniform(-0.1, 0.1, (5, 6, 3))
    grid[rng.random((5, 6)) < 0.3] = np.nan
    gcols = rng.integers(0, 256, (5, 6, 3), dtype=np.uint8)
    out: list[tuple[str, str, bytes]] = []

    def via(name: str, suffix: str, write: Callable[[Path], object]) -> None:
        p = tmp / f"seed_{name}{suffix}"
        write(p)
        out.append((name, suffix, p.read_bytes()))

    via("ply_bin", ".ply", lambda p: cio.write_ply(p, pts, cols, inten))
    via("ply_ascii", ".ply", lambda p: cio.write_ply(p, pts[:12], cols[:12], binary=False, dtype=np.float64))
    out.append(("ply_big_endian", ".ply", _big_endian_ply()))
    via("pcd_bin_organized", ".pcd", lambda p: cio.write_pcd(p, grid, gcols, rng.random((5, 6))))
    via("pcd_ascii", ".pcd", lambda p: cio.write_pcd(p, pts[:15], cols[:15], inten[:15], binary=False))
    via("npy", ".npy", lambda p: cio.write_npy(p, pts))
    via("npy_grid", ".npy", lambda p: cio.write_npy(p, grid.astype(np.float32)))
    via("npz", ".npz", lambda p: cio.write_npz(p, points=pts[:20], colors=cols[:20], intensity=inten[:20]))
    via("npz_grid", ".npz", lambda p: cio.write_npz(p, points=grid, colors=gcols))
    via("npz_compressed", ".npz", lambda p: np.savez_compressed(p, points=pts[:20], intensity=inten[:20]))
    out.append(("xyz", ".xyz", b"# x y z\n" + b"".join(b"%.4f %.4f %.4f\n" % tuple(r) for r in pts[:15])))
    out.append(("csv", ".csv", b"X,Y,Z,R,G,B,Intensity\n" + b"".join(
        b"%.3f,%.3f,%.3f,%d,%d,%d,%.2f\n" % (*pts[k], *cols[k], inten[k]) for k in range(15))))  # fmt: skip
    out.append(("txt", ".txt", b"intensity y x z\n" + b"".join(
        b"%.2f\t%.5f\t%.5f\t%.5f\n" % (inten[k], *(pts[k] / 1000)) for k in range(15))))  # fmt: skip
    try:
        import open3d as o3d

        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.round(pts / 1000, 2)))
        pc.colors = o3d.utility.Vector3dVector(cols / 255.0)
        p = tmp / "seed_pcd_compressed.pcd"
        assert o3d.io.write_point_cloud(str(p), pc, compressed=True)
        out.append(("pcd_compressed", ".pcd", p.read_bytes()))
    except ImportError:  # pragma: no cover - open3d is a dependency
        pass
    if realdata is not None:
        for name in ("plyfile_tet.ply", "small_gicp_source.ply", "pcl_bunny.pcd",
                     "pcl_table_scene_mug_stereo_textured.pcd", "laspy_simple.las"):  # fmt: skip
            out.append((f"real_{Path(name).stem}", Path(name).suffix, (realdata / name).read_bytes()))
        try:
            import laspy
            from laspy.vlrs.vlrlist import VLRList

            las = laspy.read(realdata / "laspy_simple.las")
            las14 = laspy.convert(las, point_format_id=7, file_version="1.4")
            las14.evlrs = VLRList([laspy.VLR("cpd_viewer", 1, "fuzz seed", b"x" * 100)])  # an EVLR to damage
            for name, data, suffix in (("laz", las, ".laz"), ("las14", las14, ".las"), ("laz14", las14, ".laz")):
                p = tmp / f"seed_{name}{suffix}"
                data.write(p)
                out.append((name, suffix, p.read_bytes()))
        except ImportError:  # pragma: no cover - laspy[lazrs] is a dependency
            pass
    return [(n, s, _fixed_dates(s, b), _layout(s, _fixed_dates(s, b))) for n, s, b in out]


def _fixed_dates(suffix: str, blob: bytes) -> bytes:
    """The seed with its writer's timestamps (ZIP entry times, LAS creation day and year) set to a
    fixed date, so the same seed bytes and hence the same mutations come out on every day."""
    a = bytearray(blob)
    if suffix == ".npz":
        for sig, at in ((b"PK\x03\x04", 10), (b"PK\x01\x02", 12)):
            for m in re.finditer(re.escape(sig), blob):
                if m.start() + at + 4 <= len(a):
                    a[m.start() + at : m.start() + at + 4] = struct.pack("<HH", 0, (2020 - 1980) << 9 | 1 << 5 | 1)
    elif suffix in (".las", ".laz") and len(a) >= 94:
        a[90:94] = struct.pack("<HH", 1, 2020)
    return bytes(a)


# ----------------------------------------------------------------------------------------------
# mutations
# ----------------------------------------------------------------------------------------------

Mutation = Callable[[bytes, Layout, random.Random], tuple[bytes, str]]


def truncate(b: bytes, lay: Layout, r: random.Random) -> tuple[bytes, str]:
    cut = r.choice([r.randrange(len(b) + 1), lay.header_end, max(lay.header_end - 1, 0), len(b) - 1])
    return b[:cut], f"truncate at {cut} of {len(b)}"


def zero_length(b: bytes, lay: Layout, r: random.Random) -> tuple[bytes, str]:
    return b"", "zero length"


def flip_bits(b: bytes, lay: Layout, r: random.Random) -> tuple[bytes, str]:
    a = bytearray(b)
    where = [r.randrange(len(a)) for _ in range(r.choice([1, 2, 4, 16]))] if a else []
    for i in where:
        a[i] ^= 1 << r.randrange(8)
    return bytes(a), f"flip bits at {where}"


def overwrite(b: bytes, lay: Layout, r: random.Random) -> tuple[bytes, str]:
    i = r.randrange(len(b) + 1)
    junk = r.randbytes(r.choice([1, 4, 8, 64]))
    return b[:i] + junk + b[i + len(junk) :], f"overwrite {len(junk)} bytes at {i}"


def insert(b: bytes, lay: Layout, r: random.Random) -> tuple[bytes, str]:
    i = r.choice([r.randrange(len(b) + 1), lay.header_end])
    junk = r.choice([r.randbytes(r.choice([1, 3, 100])), b"garbage line\n", b"\n\n", b"\x00" * 8, b"1 2 3\n"])
    return b[:i] + junk + b[i:], f"insert {junk[:12]!r} at {i}"


def delete(b: bytes, lay: Layout, r: random.Random) -> tuple[bytes, str]:
    i = r.randrange(len(b) + 1)
    n = r.choice([1, 2, 7, 100])
    return b[:i] + b[i + n :], f"delete {n} bytes at {i}"


def duplicate(b: bytes, lay: Layout, r: random.Random) -> tuple[bytes, str]:
    i = r.randrange(len(b) + 1)
    n = r.choice([1, 12, 256])
    return b[: i + n] + b[i : i + n] + b[i + n :], f"duplicate {n} bytes at {i}"


def _header_tokens(b: bytes, lay: Layout, pattern: bytes) -> list[re.Match[bytes]]:
    return list(re.finditer(pattern, b[: lay.header_end]))


def header_number(b: bytes, lay: Layout, r: random.Random) -> tuple[bytes, str]:
    toks = _header_tokens(b, lay, rb"-?\d+")
    if not toks:
        return flip_bits(b, lay, r)
    m, v = r.choice(toks), r.choice(EVIL_NUMBERS)
    return b[: m.start()] + v + b[m.end() :], f"header number {m.group()!r} at {m.start()} -> {v!r}"


def header_word(b: bytes, lay: Layout, r: random.Random) -> tuple[bytes, str]:
    toks = _header_tokens(b, lay, rb"'[^']*'|\([^)]*\)|[A-Za-z_][A-Za-z_0-9]*")
    if not toks:
        return flip_bits(b, lay, r)
    m, v = r.choice(toks), r.choice(EVIL_WORDS)
    return b[: m.start()] + v + b[m.end() :], f"header word {m.group()!r} at {m.start()} -> {v!r}"


def header_lines(b: bytes, lay: Layout, r: random.Random) -> tuple[bytes, str]:
    head, body = b[: lay.header_end], b[lay.header_end :]
    lines = head.split(b"\n")
    if len(lines) < 2:
        return insert(b, lay, r)
    i, j = r.randrange(len(lines) - 1), r.randrange(len(lines) - 1)
    op = r.choice(["delete", "duplicate", "swap", "garbage"])
    if op == "delete":
        del lines[i]
    elif op == "duplicate":
        lines.insert(i, lines[i])
    elif op == "swap":
        lines[i], lines[j] = lines[j], lines[i]
    else:
        lines.insert(i, r.choice([b"garbage", b"comment \xff\xfe", b"element vertex 5", b"FIELDS x", b"", b"#"]))
    return b"\n".join(lines) + body, f"header lines: {op} {i} ({j})"


def float_payload(b: bytes, lay: Layout, r: random.Random) -> tuple[bytes, str]:
    if lay.body not in ("binary", "las") or len(b) <= lay.header_end + 8:
        return text_token(b, lay, r) if lay.body == "text" else flip_bits(b, lay, r)
    a = bytearray(b)
    done = []
    for _ in range(r.choice([1, 3, 30])):
        v = r.choice(FLOAT_PAYLOADS)
        i = lay.header_end + r.randrange(0, len(a) - lay.header_end - len(v) + 1) // 4 * 4
        a[i : i + len(v)] = v
        done.append(i)
    return bytes(a), f"float payloads at {done[:5]}"


def text_token(b: bytes, lay: Layout, r: random.Random) -> tuple[bytes, str]:
    if lay.body != "text":
        return float_payload(b, lay, r) if lay.body in ("binary", "las") else flip_bits(b, lay, r)
    toks = list(re.finditer(rb"[^\s,;]+", b[lay.header_end :]))
    if not toks:
        return insert(b, lay, r)
    out, done = b, []
    for m in sorted(r.sample(toks, min(len(toks), r.choice([1, 2, 10]))), key=lambda m: -m.start()):
        v = r.choice(EVIL_TOKENS)
        s, e = lay.header_end + m.start(), lay.header_end + m.end()
        out = out[:s] + v + out[e:]
        done.append(v)
    return out, f"text tokens -> {done[:5]}"


def las_field(b: bytes, lay: Layout, r: random.Random) -> tuple[bytes, str]:
    if lay.body != "las" or len(b) < 227:
        return header_number(b, lay, r)
    off, fmt = r.choice(LAS_FIELDS)
    size = struct.calcsize(fmt)
    if fmt == "<d":
        v: float | int = r.choice([0.0, -1.0, 1e-300, 1e300, float("nan"), float("inf")])
    else:
        top = (1 << (8 * size)) - 1
        v = r.choice([0, 1, 2, 3, 10, 127, top, top // 2, r.randrange(top + 1)])
    a = bytearray(b)
    a[off : off + size] = struct.pack(fmt, v)
    return bytes(a), f"LAS field at {off} ({fmt}) -> {v}"


ZIP_FIELDS = {b"PK\x03\x04": [(6, "<H"), (8, "<H"), (14, "<I"), (18, "<I"), (22, "<I"), (26, "<H"), (28, "<H")],
              b"PK\x01\x02": [(8, "<H"), (10, "<H"), (16, "<I"), (20, "<I"), (24, "<I"), (28, "<H"), (30, "<H"),
                              (32, "<H"), (42, "<I")],
              b"PK\x05\x06": [(8, "<H"), (10, "<H"), (12, "<I"), (16, "<I"), (20, "<H")]}  # fmt: skip
"""(offset, struct format) of ZIP fields: local header, central directory entry, end record (flags,
method, CRC, compressed and uncompressed size, name/extra/comment lengths, offsets, counts)."""


def zip_field(b: bytes, lay: Layout, r: random.Random) -> tuple[bytes, str]:
    if lay.body != "zip":
        return header_number(b, lay, r)
    spots = [(m.start() + off, fmt) for sig, fields in ZIP_FIELDS.items() for m in re.finditer(re.escape(sig), b)
             for off, fmt in fields if m.start() + off + struct.calcsize(fmt) <= len(b)]  # fmt: skip
    if not spots:
        return flip_bits(b, lay, r)
    at, fmt = r.choice(spots)
    size = struct.calcsize(fmt)
    top = (1 << (8 * size)) - 1
    v = r.choice([0, 1, 8, 12, 99, top, top // 2, r.randrange(top + 1), (struct.unpack_from(fmt, b, at)[0] + 1) & top])
    a = bytearray(b)
    a[at : at + size] = struct.pack(fmt, v)
    return bytes(a), f"zip field at {at} ({fmt}) -> {v}"


LAZ_VLR_FIELDS = [(0, "<H"), (2, "<H"), (8, "<I"), (12, "<I"), (16, "<q"), (24, "<q"), (32, "<H"), (34, "<H"),
                  (36, "<H"), (38, "<H")]  # fmt: skip
"""(offset in the data, struct format) of the LASzip VLR: compressor, coder, options, chunk size,
special EVLR count and offset, item count, first item's type, size and version."""


def laz_field(b: bytes, lay: Layout, r: random.Random) -> tuple[bytes, str]:
    """A LASzip VLR field, the chunk table offset, or the chunk table's version/count, set to an evil value."""
    spots: list[tuple[int, str]] = []
    i = b.find(b"laszip encoded")
    if i >= 2:
        spots += [(i - 2 + 54 + off, fmt) for off, fmt in LAZ_VLR_FIELDS]
    if lay.body == "las" and lay.header_end + 8 <= len(b):
        spots.append((lay.header_end, "<q"))
        (table,) = struct.unpack_from("<q", b, lay.header_end)
        if 0 < table <= len(b) - 8:
            spots += [(table, "<I"), (table + 4, "<I")]
    spots = [(at, fmt) for at, fmt in spots if at + struct.calcsize(fmt) <= len(b)]
    if not spots:
        return las_field(b, lay, r)
    at, fmt = r.choice(spots)
    size = struct.calcsize(fmt)
    lo, hi = (-(1 << (8 * size - 1)), (1 << (8 * size - 1)) - 1) if fmt == "<q" else (0, (1 << (8 * size)) - 1)
    v = r.choice([lo, hi, 0, 1, -1 if lo else 2, 50000, r.randrange(lo, hi + 1),
                  struct.unpack_from(fmt, b, at)[0] + r.choice([-1, 1])])  # fmt: skip
    v = min(max(v, lo), hi)
    a = bytearray(b)
    a[at : at + size] = struct.pack(fmt, v)
    return bytes(a), f"LAZ field at {at} ({fmt}) -> {v}"


MUTATIONS: list[Mutation] = [truncate, zero_length, flip_bits, overwrite, insert, delete, duplicate,
                             header_number, header_number, header_word, header_word, header_lines,
                             float_payload, text_token, las_field, laz_field, zip_field]  # fmt: skip
"""Drawn uniformly per case (the header mutations twice: they find the most; the LAS and ZIP field
mutations fall back to a header number on other formats)."""


def mutate(blob: bytes, lay: Layout, seed: str) -> tuple[bytes, str]:
    """One deterministic mutation of ``blob`` (``seed`` picks the mutation and its arguments)."""
    r = random.Random(seed)
    m = r.choice(MUTATIONS)
    if (m in (las_field, laz_field) and lay.body != "las") or (m is zip_field and lay.body != "zip"):
        m = header_number
    out, what = m(blob, lay, r)
    if r.random() < 0.15:  # now and then a second blow
        out, what2 = r.choice(MUTATIONS)(out, _layout_or(lay, out), r)
        what = f"{what}; {what2}"
    return out, f"{m.__name__}: {what}"


def _layout_or(lay: Layout, b: bytes) -> Layout:
    return Layout(min(lay.header_end, len(b)), lay.body)


__all__ = ["Layout", "build_seeds", "mutate"]
