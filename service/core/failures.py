"""Why a match failed, in one vocabulary for the CLI, the worker pool, Celery and the API."""

from __future__ import annotations

import enum
from dataclasses import dataclass

from service.errors import InputError


class FailureKind(enum.StrEnum):
    """How a match ended without a result."""

    #: the user's data or parameters (HTTP 422, CLI exit 2)
    INPUT = "input"
    #: the process ran out of memory (CLI exit 3)
    MEMORY = "memory"
    #: it ran past the job time limit
    TIMEOUT = "timeout"
    #: a fault of ours (a bug, a broken model file)
    INTERNAL = "internal"
    #: the worker process was lost while matching (killed, crashed); the job may run again
    DIED = "died"
    #: the server stopped while the match ran; the job runs again at the next start
    STOPPED = "stopped"
    #: the client cancelled or dismissed it
    CANCELLED = "cancelled"


#: CLI exit status per kind (anything not listed: 1)
EXIT_CODES = {FailureKind.INPUT: 2, FailureKind.MEMORY: 3}


@dataclass(frozen=True)
class Failure:
    kind: FailureKind
    message: str

    @property
    def exit_code(self) -> int:
        return EXIT_CODES.get(self.kind, 1)


def describe(exc: BaseException) -> Failure:
    """The kind and the one-line message of an exception raised by a match."""
    if isinstance(exc, InputError):
        return Failure(FailureKind.INPUT, str(exc))
    if isinstance(exc, MemoryError):
        return Failure(
            FailureKind.MEMORY,
            "out of memory; lower the memory budget (--memory-mb, "
            "DEEPSIM_WORKER_MEMORY_MB), the disparity range or the image size",
        )
    return Failure(FailureKind.INTERNAL, f"internal error: {type(exc).__name__}: {exc}")
