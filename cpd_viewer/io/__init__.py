"""Scan files in and out: the only package that parses point-cloud files.

``load_scan`` is the one entry for reading: it returns a :class:`~cpd_viewer.scan.Scan` in
millimetres with the NaN/inf points dropped and counted, or raises one ``ScanLoadError`` line
naming the file and the problem. Writers (``write_ply``, ``write_pcd``, ``write_npy``,
``write_npz``, ``save_scan``) go through :mod:`cpd_viewer.atomic`, so a reader never sees a
half-written file.

One module per format (as trimesh's ``exchange/``): ``ply`` (ascii, binary little/big endian),
``pcd`` (ascii, binary, binary_compressed with ``lzf``; organized clouds), ``text``
(XYZ/TXT/CSV), ``npy`` (NPY, NPZ), ``las`` (LAS/LAZ through laspy, imported only for them);
``units`` decides the file's length unit; ``load`` and ``save`` dispatch on the suffix.
Plain numpy otherwise: importing this package imports neither open3d nor laspy.
"""

from __future__ import annotations

from cpd_viewer.io.load import SCAN_SUFFIXES as SCAN_SUFFIXES
from cpd_viewer.io.load import load_scan as load_scan
from cpd_viewer.io.lzf import lzf_decompress as lzf_decompress
from cpd_viewer.io.npy import write_npy as write_npy
from cpd_viewer.io.npy import write_npz as write_npz
from cpd_viewer.io.pcd import write_pcd as write_pcd
from cpd_viewer.io.ply import write_ply as write_ply
from cpd_viewer.io.save import save_scan as save_scan
from cpd_viewer.io.units import AUTO_METRES_BELOW as AUTO_METRES_BELOW
from cpd_viewer.io.units import UNITS as UNITS

__all__ = [
    "AUTO_METRES_BELOW",
    "SCAN_SUFFIXES",
    "UNITS",
    "load_scan",
    "lzf_decompress",
    "save_scan",
    "write_npy",
    "write_npz",
    "write_pcd",
    "write_ply",
]
