"""Errors of the job backends, raised to the API."""

from __future__ import annotations

from service.core.failures import FailureKind


class QueueFull(Exception):
    """No room in the waiting queue; ``retry_after`` is a suggestion in seconds."""

    def __init__(self, retry_after: int):
        super().__init__(f"queue full; retry in {retry_after} s")
        self.retry_after = retry_after


class TaskFailed(Exception):
    """The match ended without a result; ``kind`` says why."""

    def __init__(self, kind: FailureKind | str, message: str, field: str | None = None, code: str | None = None):
        super().__init__(message)
        self.kind = FailureKind(kind)
        #: the request field at fault (``Failure.field``), as the worker sent it
        self.field = field
        #: the refusal's code (``Failure.code``), as the worker sent it
        self.code = code
