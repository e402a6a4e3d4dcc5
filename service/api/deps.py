"""Dependencies shared by the routers: settings, the job backend, the API key check."""

from __future__ import annotations

import hmac

from fastapi import Depends, Request
from fastapi.security import APIKeyHeader

from service.api.problems import Problem
from service.core.settings import Settings
from service.jobs.backend import JobBackend

_api_key_header = APIKeyHeader(name="X-API-Key", auto_error=False, description="needed when DEEPSIM_API_KEY is set")


def settings(request: Request) -> Settings:
    return request.app.state.settings


def backend(request: Request) -> JobBackend:
    return request.app.state.backend


def require_api_key(request: Request, key: str | None = Depends(_api_key_header)) -> None:
    expected = request.app.state.settings.api_key
    if expected is None:
        return
    given = (key or "").encode()
    if not hmac.compare_digest(given, expected.get_secret_value().encode()):
        raise Problem(
            401,
            "missing or wrong X-API-Key header",
            field="X-API-Key",
            slug="unauthorized",
            headers={"WWW-Authenticate": "ApiKey"},
        )
