"""The FastAPI application: settings, logging, the worker pool and job store started in the
lifespan, routers mounted with the API key dependency (health and the web page's static files
excepted)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os

from fastapi import Depends, FastAPI

from service import __version__
from service.api import deps, problems
from service.api.middleware import RequestMiddleware
from service.api.routers import health, jobs, match, models, ops, ui
from service.core import logs
from service.core.metrics import Metrics
from service.core.settings import Settings
from service.jobs.backend import create_backend

log = logging.getLogger("deepsim.api")


async def _sweep_forever(backend, settings: Settings) -> None:
    """Every ``retention_sweep_s``, remove the jobs that ended over ``retention_hours`` ago."""
    assert settings.retention_hours is not None
    while True:
        try:
            gone = await asyncio.to_thread(backend.sweep, settings.retention_hours * 3600.0)
            if gone:
                log.info("retention: removed finished jobs", extra={"jobs": len(gone)})
        except Exception:  # a sweep that fails is retried at the next period, never fatal
            log.exception("retention sweep failed")
        await asyncio.sleep(settings.retention_sweep_s)


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    if settings.models_dir is not None:
        os.environ["DEEPSIM_MODELS_DIR"] = str(settings.models_dir)
    metrics = Metrics()

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        logs.configure(settings.log_level)
        backend = create_backend(settings, metrics)
        backend.start()
        app.state.backend = backend
        log.info(
            "service started",
            extra={
                "backend": settings.backend,
                "workers": settings.workers,
                "threads_per_worker": settings.threads_per_worker,
                "data_dir": str(settings.data_dir),
                "version": __version__,
            },
        )
        sweeper = asyncio.create_task(_sweep_forever(backend, settings)) if settings.retention_hours else None
        try:
            yield
        finally:
            if sweeper is not None:
                sweeper.cancel()
            log.info("service stopping", extra={"grace_s": settings.shutdown_grace_s})
            backend.close(settings.shutdown_grace_s)

    app = FastAPI(
        title="DeepSim",
        version=__version__,
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
        openapi_url=None,
        description="Dense stereo matching (NCC and learned similarity, SGM). Disparity d: left pixel (x, y) "
        "matches right pixel (x - d, y). Masks: non-zero = valid.",
    )
    app.state.settings = settings
    app.state.metrics = metrics
    problems.install(app)
    guarded = [Depends(deps.require_api_key)]
    app.include_router(health.router)
    app.include_router(ui.router)
    for r in (models.router, match.router, jobs.router, ops.router):
        app.include_router(r, dependencies=guarded)
    app.add_middleware(
        RequestMiddleware,
        max_body=settings.max_upload_bytes,
        metrics=metrics,
        body_idle_timeout_s=settings.body_idle_timeout_s,
    )
    return app
