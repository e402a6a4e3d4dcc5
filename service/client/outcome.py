"""What became of each manifest row, shared by the batch runner and its reporters."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

Status = Literal["done", "failed", "skipped"]


@dataclass
class Outcome:
    """One row's end: ``done`` (results downloaded), ``failed`` (``reason`` says why) or
    ``skipped`` (finished in an earlier run); ``seconds`` of wall time in this run."""

    row: str
    status: Status
    job: str | None = None
    reason: str | None = None
    seconds: float = 0.0


@dataclass
class Summary:
    """Every row's outcome, the run's wall time (s) and the HTTP retries it took."""

    outcomes: list[Outcome] = field(default_factory=list)
    seconds: float = 0.0
    retries: int = 0

    def count(self, status: Status) -> int:
        return sum(o.status == status for o in self.outcomes)

    @property
    def failed(self) -> list[Outcome]:
        return [o for o in self.outcomes if o.status == "failed"]
