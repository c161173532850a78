"""Helpers of the scan I/O tests: independent reference readers (deliberately simple; not cpd_viewer
code), hand-made file bytes, and checks."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]


def no_temp_left(d: Path) -> None:
    assert not [p.name for p in d.iterdir() if p.name.endswith(".tmp")]


_PLY_NP = {"float": "f4", "double": "f8", "uchar": "u1", "int": "i4", "ushort": "u2", "short": "i2", "uint": "u4"}


def ref_read_ply_vertices(path: Path) -> np.ndarray:
    """Structured vertex array of a PLY whose first element is 'vertex' (scalar properties only)."""
    blob = path.read_bytes()
    end = blob.index(b"end_header") + len(b"end_header\n")
    header = blob[:end].decode().splitlines()
    fmt = header[1].split()[1]
    n, props = 0, []
    for line in header:
        w = line.split()
        if w[:2] == ["element", "vertex"]:
            n = int(w[2])
        elif w[0] == "element":
            break
        elif w[0] == "property" and n:
            props.append((w[2], _PLY_NP[w[1]]))
    if fmt == "ascii":
        rows = np.loadtxt(blob[end:].decode().splitlines()[:n], ndmin=2)
        out = np.empty(n, dtype=[(name, t) for name, t in props])
        for k, (name, _) in enumerate(props):
            out[name] = rows[:, k]
        return out
    e = "<" if fmt == "binary_little_endian" else ">"
    return np.frombuffer(blob, dtype=[(name, e + t) for name, t in props], count=n, offset=end)


def ref_read_ascii_pcd(path: Path) -> tuple[list[str], np.ndarray]:
    lines = path.read_text().splitlines()
    i = next(k for k, line in enumerate(lines) if line.startswith("DATA"))
    fields = next(line.split()[1:] for line in lines if line.startswith("FIELDS"))
    return fields, np.loadtxt(lines[i + 1 :], ndmin=2)


def o3d_points_colors(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    o3d = pytest.importorskip("open3d")
    pc = o3d.io.read_point_cloud(str(path), remove_nan_points=False, remove_infinite_points=False)
    cols = np.round(np.asarray(pc.colors) * 255).astype(np.uint8) if pc.has_colors() else None
    return np.asarray(pc.points), cols


def organized_grid(rng, h=6, w=8):
    grid = rng.uniform(-100, 100, (h, w, 3)) + (0, 0, 600)
    holes = rng.random((h, w)) < 0.3
    grid[holes] = np.nan
    cols = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    cols[holes] = 0
    return grid, holes, cols


def ply_bytes(n: int, body: bytes = b"", props: str = "property float x\nproperty float y\nproperty float z\n",
              fmt: str = "binary_little_endian") -> bytes:  # fmt: skip
    """A PLY file of one vertex element with ``props`` and the raw ``body`` after the header."""
    return f"ply\nformat {fmt} 1.0\nelement vertex {n}\n{props}end_header\n".encode() + body


def pcd_bytes(n: int, data: str, body: bytes, w: int | None = None, h: int = 1) -> bytes:
    """A PCD file of float x y z, ``n`` points (``w`` x ``h``), ``DATA data`` and the raw ``body``."""
    w = n if w is None else w
    return (
        f"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {w}\nHEIGHT {h}\n"
        f"POINTS {n}\nDATA {data}\n"
    ).encode() + body


def npy_bytes(arr: np.ndarray, pickle: bool = False) -> bytes:
    """``arr`` as the bytes of an ``.npy`` file."""
    import io

    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=pickle)
    return buf.getvalue()


def npz_bytes(tmp_path: Path, **arrays) -> bytes:
    """``arrays`` as the bytes of an uncompressed ``.npz`` file (written through ``tmp_path``)."""
    p = tmp_path / "_tmp_src.npz"
    np.savez(p, **arrays)
    return p.read_bytes()
