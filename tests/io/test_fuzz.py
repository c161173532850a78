"""Fuzz ``load_scan``: hundreds of seeded mutations of valid files of every format it reads.

Every case must end, within a per-file time limit and without a large allocation, in either a
valid ``Scan`` or a ``ScanLoadError`` whose one line names the file and comes from a reader's own
check (not from the catch-all in ``load_scan``, which is there for users, not to hide bugs).
Failing cases keep their file under the test's ``tmp_path`` and name the mutation, so each one
reproduces with ``load_scan(path)``.
"""

from __future__ import annotations

import threading
import tracemalloc
import warnings
from pathlib import Path

import numpy as np
import pytest
from fuzz_mutations import Layout, build_seeds, mutate

from cpd_viewer import io as cio
from cpd_viewer.errors import ScanLoadError
from cpd_viewer.scan import Scan

SEED = 20250611
"""Base of every case's random seed (a case's seed is ``f"{SEED}:{seed name}:{k}"``)."""
CASES = 40
"""Mutations per seed file (fewer for the two big real files, see ``_CASES``)."""
_CASES = {"real_pcl_table_scene_mug_stereo_textured": 6, "real_small_gicp_source": 10}
SEED_NAMES = ["ply_bin", "ply_ascii", "ply_big_endian", "pcd_bin_organized", "pcd_ascii", "pcd_compressed", "npy",
              "npy_grid", "npz", "npz_grid", "npz_compressed", "xyz", "csv", "txt", "real_plyfile_tet",
              "real_small_gicp_source", "real_pcl_bunny", "real_pcl_table_scene_mug_stereo_textured",
              "real_laspy_simple", "laz", "las14", "laz14"]  # fmt: skip
TIME_LIMIT_S = 20.0
"""Per file: a hang detector (a valid load takes milliseconds), not a speed assertion."""
TRACE_BELOW = 1 << 20
"""Allocations are traced (``tracemalloc``) for files below this size; above it tracing slows the
pure-Python LZF decoder ~25x and the small seeds of the same formats check the same logic."""


def memory_cap(file_size: int) -> int:
    """Largest allocation a load may make: what the data can hold (LZF expands at most ~88x), never
    what a header merely claims."""
    return (16 << 20) + 128 * file_size


@pytest.fixture(scope="module")
def seeds(
    tmp_path_factory: pytest.TempPathFactory, request: pytest.FixtureRequest
) -> dict[str, tuple[str, bytes, Layout]]:
    """Every seed by name: ``(suffix, bytes, layout)``; the real files only when ../shared is there."""
    try:
        realdata: Path | None = request.getfixturevalue("realdata")
    except pytest.skip.Exception:
        realdata = None
    built = build_seeds(tmp_path_factory.mktemp("fuzz_seeds"), realdata)
    return {name: (suffix, blob, lay) for name, suffix, blob, lay in built}


def _load(path: Path, units: str) -> tuple[str, object, int]:
    """``("done", Scan or exception, peak bytes)`` or ``("hang", None, 0)``; the load runs in a
    daemon thread the caller abandons on overrun."""
    box: dict[str, object] = {}

    def run() -> None:
        try:
            box["value"] = cio.load_scan(path, units=units)
        except BaseException as err:  # noqa: BLE001 - everything is reported
            box["value"] = err

    worker = threading.Thread(target=run, name=f"fuzz-load {path.name}", daemon=True)
    trace = path.stat().st_size < TRACE_BELOW
    if trace:
        tracemalloc.start()
    try:
        worker.start()
        worker.join(TIME_LIMIT_S)
        if worker.is_alive():
            return "hang", None, 0
        return "done", box["value"], tracemalloc.get_traced_memory()[1] if trace else 0
    finally:
        if trace:
            tracemalloc.stop()


def scan_problem(scan: object) -> str | None:
    """Why ``scan`` is not a valid result of ``load_scan``, or None."""
    if not isinstance(scan, Scan):
        return f"returned {type(scan).__name__}, not a Scan"
    p, n = scan.points, scan.n_points
    if p.dtype != np.float64 or p.ndim != 2 or p.shape[1] != 3 or not p.flags.c_contiguous:
        return f"points {p.dtype} {p.shape}"
    if n == 0 or not np.isfinite(p).all():
        return f"{n} points, finite: {bool(np.isfinite(p).all())}"
    if scan.n_input < n or scan.n_nonfinite != scan.n_input - n:
        return f"counts: n_input {scan.n_input}, n_nonfinite {scan.n_nonfinite}, {n} points"
    if scan.colors is not None and (scan.colors.dtype != np.uint8 or scan.colors.shape != (n, 3)):
        return f"colors {scan.colors.dtype} {scan.colors.shape}"
    if scan.intensity is not None and (scan.intensity.dtype != np.float32 or scan.intensity.shape != (n,)):
        return f"intensity {scan.intensity.dtype} {scan.intensity.shape}"
    if scan.organized_shape is not None:
        h, w = scan.organized_shape
        idx = scan.pixel_index
        if h * w != scan.n_input or idx is None or len(idx) != n:
            return f"organized {h} x {w} for {scan.n_input} inputs, pixel_index {None if idx is None else len(idx)}"
        if (np.diff(idx) <= 0).any() or idx[0] < 0 or idx[-1] >= h * w:
            return "pixel_index not strictly increasing within the grid"
    if not (np.isfinite(scan.scale_to_mm) and scan.scale_to_mm > 0):
        return f"scale_to_mm {scan.scale_to_mm}"
    return None


def case_problem(path: Path, units: str = "auto") -> str | None:
    """Load ``path`` and say what is wrong with the outcome, or None."""
    size = path.stat().st_size
    outcome, value, peak = _load(path, units)
    if outcome == "hang":
        return f"no result after {TIME_LIMIT_S:g} s"
    if peak > memory_cap(size):
        return f"allocated {peak:,} bytes for a {size:,}-byte file"
    if isinstance(value, ScanLoadError):
        msg = str(value)
        if "\n" in msg or not msg.startswith(f"{path}: ") or len(msg) <= len(f"{path}: "):
            return f"message is not one line naming the file: {msg!r}"
        if value.__cause__ is not None:  # load_scan's catch-all: the reader did not see it coming
            return f"unanticipated {type(value.__cause__).__name__}: {msg}"
        if "not enough memory" in msg:
            return msg
        return None
    if isinstance(value, BaseException):
        return f"raised {type(value).__name__}: {value}"
    return scan_problem(value)


def run_cases(cases: list[tuple[Path, str]]) -> list[str]:
    """Problems of every ``(path, what)`` case (the passing files are removed). Every fourth case is
    read with ``units='m'`` (the given-unit path: scaling by 1000 can overflow), the rest with 'auto'."""
    problems = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numpy overflow/cast warnings on hostile values are fine
        for k, (path, what) in enumerate(cases):
            units = "m" if k % 4 == 3 else "auto"
            problem = case_problem(path, units)
            if problem is None:
                path.unlink()
            else:
                problems.append(f"{path.name} [{what}; units={units}]: {problem}")
    return problems


def test_seeds_are_valid_and_cover_every_suffix(seeds):
    assert {s for s, _, _ in seeds.values()} == set(cio.SCAN_SUFFIXES)
    assert set(seeds) <= set(SEED_NAMES)
    for name, (_, blob, _) in seeds.items():
        assert blob, name
    total = sum(_CASES.get(n, CASES) for n in SEED_NAMES)
    assert total >= 500, total


@pytest.mark.parametrize("name", SEED_NAMES)
def test_fuzz_mutations(seeds, name, tmp_path):
    if name not in seeds:
        pytest.skip(f"seed {name} needs ../shared/realdata, open3d or laspy")
    suffix, blob, lay = seeds[name]
    src = tmp_path / f"{name}{suffix}"
    src.write_bytes(blob)
    assert scan_problem(cio.load_scan(src)) is None  # the seed itself is valid
    cases = []
    for k in range(_CASES.get(name, CASES)):
        data, what = mutate(blob, lay, f"{SEED}:{name}:{k}")
        path = tmp_path / f"{name}_{k:03d}{suffix}"
        path.write_bytes(data)
        cases.append((path, what))
    problems = run_cases(cases)
    assert not problems, f"{len(problems)} of {len(cases)} cases:\n" + "\n".join(problems[:25])


def test_fuzz_every_seed_under_every_suffix(seeds, tmp_path):
    """A file named for another format (a PLY called .pcd, a LAS called .npy...): a valid scan or one line."""
    cases = []
    for name, (suffix, blob, _) in seeds.items():
        if len(blob) > 100_000:
            continue
        for other in cio.SCAN_SUFFIXES:
            if other != suffix:  # the same reader (.las as .laz, .csv as .xyz) gives a valid scan: fine too
                path = tmp_path / f"{name}_as{other}"
                path.write_bytes(blob)
                cases.append((path, f"{name} named {other}"))
    assert len(cases) > 100
    problems = run_cases(cases)
    assert not problems, f"{len(problems)} of {len(cases)} cases:\n" + "\n".join(problems[:25])


def test_harness_flags_every_kind_of_failure(monkeypatch, tmp_path):
    """The checks above can fail: each kind of bad outcome of a load is reported."""
    path = tmp_path / "x.ply"
    path.write_bytes(b"ply\n")
    release = threading.Event()

    def hang(p, units):
        release.wait()
        raise ScanLoadError(f"{p}: released")

    def chained(p, units):
        try:
            raise KeyError("k")
        except KeyError as err:
            raise ScanLoadError(f"{p}: cannot read it (KeyError: 'k')") from err

    def big(p, units):
        np.empty(32 << 20, np.uint8)  # counted by tracemalloc, never touched
        raise ScanLoadError(f"{p}: fine message")

    bad_scan = Scan(points=np.zeros((2, 3)), n_input=2, n_nonfinite=1)
    fakes = {
        "raised ValueError": lambda p, units: (_ for _ in ()).throw(ValueError("x")),
        "unanticipated KeyError": chained,
        "message is not one line": lambda p, units: (_ for _ in ()).throw(ScanLoadError(f"{p}: a\nb")),
        "allocated": big,
        "counts: n_input 2, n_nonfinite 1": lambda p, units: bad_scan,
        "returned str, not a Scan": lambda p, units: "scan",
        "no result after 0.2 s": hang,
    }
    try:
        for expected, fake in fakes.items():
            if fake is hang:
                monkeypatch.setattr(f"{__name__}.TIME_LIMIT_S", 0.2)
            monkeypatch.setattr(cio, "load_scan", lambda p, units="auto", fake=fake: fake(p, units))
            problem = case_problem(path)
            assert problem is not None and expected in problem, (expected, problem)
    finally:
        release.set()  # let the abandoned 'hang' thread finish
    monkeypatch.setattr(cio, "load_scan", lambda p, units="auto": (_ for _ in ()).throw(ScanLoadError(f"{p}: ok")))
    assert case_problem(path) is None
