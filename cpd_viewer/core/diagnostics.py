"""Stage diagnostics: pass / warn / fail with one-line messages and numeric metrics."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

Status = Literal["pass", "warn", "fail"]


@dataclass(frozen=True)
class Diagnostics:
    """What a stage says about its own result. ``messages`` are complete one-line sentences."""

    stage: str
    status: Status = "pass"
    messages: tuple[str, ...] = ()
    metrics: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status != "fail"

    def summary(self) -> str:
        head = f"{self.stage}: {self.status}"
        return head + (f" ({'; '.join(self.messages)})" if self.messages else "")


class DiagnosticsBuilder:
    """Collects warnings/failures while a stage runs; ``build()`` freezes them."""

    def __init__(self, stage: str) -> None:
        self.stage = stage
        self.status: Status = "pass"
        self.messages: list[str] = []
        self.metrics: dict[str, Any] = {}

    def warn(self, message: str) -> None:
        if self.status == "pass":
            self.status = "warn"
        self.messages.append(message)

    def fail(self, message: str) -> None:
        self.status = "fail"
        self.messages.append(message)

    def metric(self, **kw: Any) -> None:
        self.metrics.update(kw)

    def build(self) -> Diagnostics:
        return Diagnostics(self.stage, self.status, tuple(self.messages), dict(self.metrics))
