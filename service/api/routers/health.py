"""Liveness and readiness (no API key: probes must work without secrets)."""

from __future__ import annotations

from fastapi import APIRouter, Depends
from fastapi.responses import JSONResponse

from service import __version__
from service.api import deps
from service.api.schemas import Health, Readiness
from service.jobs.runner import JobRunner

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health, summary="the process answers")
def healthz() -> Health:
    return Health(status="ok", version=__version__)


@router.get("/readyz", response_model=Readiness, responses={503: {"model": Readiness}},
            summary="models loaded and workers up")
def readyz(runner: JobRunner = Depends(deps.runner)):
    stats = runner.pool.stats()
    reason = None
    if runner.pool.broken:
        reason = f"models cannot be loaded: {runner.pool.broken}"
    elif stats["ready"] == 0:
        reason = "no worker has loaded the models yet" if stats["alive"] else "no worker process is running"
    body = Readiness(ready=reason is None, reason=reason, workers=stats,
                     models=[m["name"] for m in runner.pool.models])
    return JSONResponse(body.model_dump(), status_code=200 if reason is None else 503,
                        headers=None if reason is None else {"Retry-After": "5"})
