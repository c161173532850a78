"""The one atomic writer: all or nothing, normal permissions, fsync, safe under threads."""

from __future__ import annotations

import json
import os
import stat
import threading
from pathlib import Path

import numpy as np
import pytest

from cpd_viewer import atomic
from cpd_viewer.jsonable import dumps, jsonable


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_file_mode_follows_the_umask_not_mkstemp(tmp_path: Path) -> None:
    out = atomic.write_text(tmp_path / "a.txt", "x")
    assert _mode(out) == 0o666 & ~atomic.UMASK


def test_failure_keeps_the_old_file_and_leaves_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / "keep.json"
    atomic.write_json(target, {"v": 1})
    with pytest.raises(RuntimeError), atomic.atomic_write(target, "w") as fh:
        fh.write('{"v": 2, "half')
        raise RuntimeError("killed mid-write")
    assert json.loads(target.read_text()) == {"v": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.json"]


def test_missing_parent_is_created_or_refused(tmp_path: Path) -> None:
    atomic.write_bytes(tmp_path / "a" / "b" / "c.bin", b"123")
    assert (tmp_path / "a" / "b" / "c.bin").read_bytes() == b"123"
    with pytest.raises(FileNotFoundError), atomic.atomic_write(tmp_path / "nope" / "x", mkdir=False) as fh:
        fh.write(b"")


def test_atomic_path_for_writers_that_need_a_name(tmp_path: Path) -> None:
    target = tmp_path / "arr.npy"
    with atomic.atomic_path(target, suffix=".npy") as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".npy" and not target.exists()
        np.save(tmp, np.arange(3))
    assert np.load(target).tolist() == [0, 1, 2]
    assert _mode(target) == atomic.FILE_MODE
    with pytest.raises(ValueError), atomic.atomic_path(target) as tmp:
        tmp.write_bytes(b"garbage")
        raise ValueError("no")
    assert np.load(target).tolist() == [0, 1, 2]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["arr.npy"]


def test_many_threads_writing_the_same_and_other_files(tmp_path: Path) -> None:
    """Readers only ever see a whole file; the umask is never touched (no race)."""
    umask_seen: list[int] = []
    errors: list[BaseException] = []
    shared = tmp_path / "shared.json"
    atomic.write_json(shared, {"writer": -1, "payload": list(range(2000))})
    stop = threading.Event()

    def reader() -> None:
        while not stop.is_set():
            try:
                data = json.loads(shared.read_text())
                assert len(data["payload"]) == 2000
            except BaseException as err:  # pragma: no cover - the failure we test for
                errors.append(err)
                return

    def writer(i: int) -> None:
        try:
            for j in range(25):
                atomic.write_json(shared, {"writer": i, "payload": list(range(2000))})
                atomic.write_bytes(tmp_path / f"own-{i}-{j}.bin", bytes([i]) * 100)
        except BaseException as err:  # pragma: no cover
            errors.append(err)

    readers = [threading.Thread(target=reader) for _ in range(2)]
    writers = [threading.Thread(target=writer, args=(i,)) for i in range(8)]
    for t in readers + writers:
        t.start()
    for t in writers:
        t.join()
    stop.set()
    for t in readers:
        t.join()
    mask = os.umask(0o022)
    os.umask(mask)
    umask_seen.append(mask)
    assert not errors
    assert umask_seen == [atomic.UMASK]
    assert all(_mode(p) == atomic.FILE_MODE for p in tmp_path.iterdir())
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_jsonable_cleans_numpy_nan_paths_and_dataclasses() -> None:
    from dataclasses import dataclass

    @dataclass
    class D:
        a: float
        b: tuple[int, ...]

    value = {
        1: np.float32(1.5),
        "nan": float("nan"),
        "arr": np.array([1.0, np.inf]),
        "p": Path("/x"),
        "d": D(np.nan, (1, 2)),
        "i": np.int64(3),
        "s": {2, 1},
    }
    assert jsonable(value) == {
        "1": 1.5,
        "nan": None,
        "arr": [1.0, None],
        "p": "/x",
        "d": {"a": None, "b": [1, 2]},
        "i": 3,
        "s": [1, 2],
    }
    assert dumps({"b": 1, "a": np.float64(0.5)}) == '{"a": 0.5, "b": 1}'
    with pytest.raises(TypeError, match="object"):
        jsonable(object())
