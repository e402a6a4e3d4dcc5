"""The messages between the worker pool (``pool.py``) and its worker processes (``worker.py``).

Pool to worker: a ``TaskMessage``, or None to stop. Worker to pool: ``Ready`` or ``Broken`` once
after start, then ``Progress`` messages and one ``Done`` or ``Failed`` per task. All are sent
pickled over a ``multiprocessing`` pipe.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from service.core.failures import FailureKind


@dataclass(frozen=True)
class TaskMessage:
    id: str
    #: the job's match request (``service.core.request.MatchRequest.model_dump()``)
    request: dict[str, Any]
    max_pixels: int | None = None
    job_id: str | None = None
    #: also write bundle.zip next to the outputs
    bundle: bool = False


@dataclass(frozen=True)
class Ready:
    """The worker loaded and checked every model: their names and SHA-256."""

    pid: int
    #: name and SHA-256 of every graph, per model
    models: list[dict[str, Any]]


@dataclass(frozen=True)
class Broken:
    """The worker cannot load the models; it exits."""

    pid: int
    reason: str


@dataclass(frozen=True)
class Progress:
    task: str
    #: 0..1 of the whole match
    fraction: float
    stage: str


@dataclass(frozen=True)
class Done:
    task: str
    #: the match's metadata.json
    metadata: dict[str, Any]


@dataclass(frozen=True)
class Failed:
    task: str
    kind: FailureKind
    message: str
    #: the request field at fault, for an input failure that names one
    field: str | None = None
    #: the refusal's code (``service.core.refusals``), for an input failure that is one
    code: str | None = None


WorkerMessage = Ready | Broken | Progress | Done | Failed
