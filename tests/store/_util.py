"""Helpers of the store tests (constants, fake hashes, the child-process driver)."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
WORKER = HERE / "_worker.py"
DATA = HERE / "data"
CFG = "cfg0123456789abc"


def sha(name: object) -> str:
    """A deterministic fake content hash."""
    return hashlib.sha256(str(name).encode()).hexdigest()


class Child:
    """A ``_worker.py`` process with a start barrier and a line-per-commit report."""

    def __init__(self, *args: object) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, str(WORKER), *map(str, args)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1,
        )  # fmt: skip
        first = self.proc.stdout.readline().strip()
        if first != "ready":
            self.proc.kill()
            raise RuntimeError(f"worker did not start: {first!r} {self.proc.stderr.read()}")

    def go(self) -> None:
        self.proc.stdin.write("go\n")
        self.proc.stdin.flush()

    def readline(self) -> str:
        return self.proc.stdout.readline().strip()

    def finish(self, timeout: float = 120) -> list[str]:
        out, err = self.proc.communicate(timeout=timeout)
        assert self.proc.returncode == 0, err
        assert "locked" not in err and "Traceback" not in err, err
        return out.split()
