"""Why a match failed, in one vocabulary for the CLI, the worker pool, Celery and the API."""

from __future__ import annotations

import enum
from collections.abc import Mapping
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
    #: a fault of ours (a bug)
    INTERNAL = "internal"
    #: the installation: its models folder, a card or a graph missing or damaged (HTTP 500: the
    #: server's fault, never the client's 422; CLI exit 2, naming what to fix)
    CONFIG = "config"
    #: the worker process was lost while matching (killed, crashed); the job may run again
    DIED = "died"
    #: the server stopped while the match ran; the job runs again at the next start
    STOPPED = "stopped"
    #: the client cancelled or dismissed it
    CANCELLED = "cancelled"


#: CLI exit status per kind (anything not listed: 1)
EXIT_CODES = {FailureKind.INPUT: 2, FailureKind.CONFIG: 2, FailureKind.MEMORY: 3}


@dataclass(frozen=True)
class Failure:
    kind: FailureKind
    message: str
    #: the request field at fault (an input failure that names one), carried as is across the
    #: worker boundary so that nothing parses it back out of the message
    field: str | None = None
    #: the refusal's code (``service.core.refusals.REFUSALS``) of an input failure that is one
    code: str | None = None

    @property
    def exit_code(self) -> int:
        return EXIT_CODES.get(self.kind, 1)


def describe(exc: BaseException, inputs: Mapping[str, str | None] | None = None) -> Failure:
    """The kind, the one-line message and the field at fault of an exception raised by a match.
    ``inputs``: the request's files (field -> path); an input error about one of them (its
    message starts with the path, as the image readers write it) names that field."""
    if isinstance(exc, InputError):
        if getattr(exc, "server_side", False):  # the installation, not the request (ModelsBroken)
            return Failure(FailureKind.CONFIG, str(exc))
        message, field = str(exc), getattr(exc, "field", None)
        if field is None and inputs:
            field = next((f for f, p in inputs.items() if p and message.startswith(f"{p}:")), None)
        return Failure(FailureKind.INPUT, message, field, getattr(exc, "code", None))
    if isinstance(exc, MemoryError):
        return Failure(
            FailureKind.MEMORY,
            "out of memory; lower the memory budget (--memory-mb, "
            "DEEPSIM_WORKER_MEMORY_MB), the disparity range or the image size",
        )
    return Failure(FailureKind.INTERNAL, f"internal error: {type(exc).__name__}: {exc}")
