"""Liveness and readiness (no API key: probes must work without secrets)."""

from __future__ import annotations

from fastapi import APIRouter, Depends
from fastapi.responses import JSONResponse

from service import __version__
from service.api import deps
from service.api.schemas import Health, Readiness
from service.jobs.backend import JobBackend

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health, summary="the process answers")
def healthz() -> Health:
    return Health(status="ok", version=__version__)


@router.get(
    "/readyz", response_model=Readiness, responses={503: {"model": Readiness}}, summary="models loaded and workers up"
)
def readyz(backend: JobBackend = Depends(deps.backend)):
    reason, models = backend.readiness()
    body = Readiness(ready=reason is None, reason=reason, workers=backend.stats(), models=models)
    return JSONResponse(
        body.model_dump(),
        status_code=200 if reason is None else 503,
        headers=None if reason is None else {"Retry-After": "5"},
    )
