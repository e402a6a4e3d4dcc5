"""POST /v1/match: a small pair matched while the client waits; answers the ZIP (or NPZ)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import shutil
from collections.abc import Coroutine
from typing import Any, Literal, TypeVar

from fastapi import APIRouter, Depends, File, Form, Request, UploadFile
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from service.api import deps, inputs
from service.api.problems import Problem
from service.api.schemas import PROBLEM_RESPONSES
from service.core.failures import FailureKind
from service.core.request import MatchParams
from service.core.settings import Settings
from service.errors import with_field_names
from service.io import bundle
from service.jobs.backend import JobBackend
from service.jobs.errors import QueueFull, TaskFailed
from service.plan import Limits

T = TypeVar("T")

router = APIRouter(tags=["match"])
log = logging.getLogger(__name__)

#: how often a waiting synchronous match looks whether its client is still there, seconds
DISCONNECT_POLL_S = 0.25


class ClientGone(Exception):
    """The client of a synchronous match disconnected before its answer."""


async def _unless_gone(http: Request, work: Coroutine[Any, Any, T]) -> T:
    """Await ``work`` while the client stays connected; if it goes, cancel ``work`` (the backend
    stops the match: its worker is killed as for a cancelled job) and raise ClientGone."""
    task = asyncio.ensure_future(work)
    try:
        while True:
            done, _ = await asyncio.wait({task}, timeout=DISCONNECT_POLL_S)
            if done:
                return task.result()
            if await http.is_disconnected():
                task.cancel()
                with contextlib.suppress(BaseException):
                    await task
                raise ClientGone
    finally:
        if not task.done():
            task.cancel()


@router.post(
    "/v1/match",
    summary="match a small pair now",
    response_class=Response,
    responses={
        200: {
            "content": {"application/zip": {}, "application/x-npz": {}},
            "description": "disparity.tif, similarity.tif, occlusion.tif, metadata.json",
        },
        **PROBLEM_RESPONSES,
    },
)
async def match_now(
    http: Request,
    left: UploadFile = File(..., description="left image (TIFF, PNG or JPEG; 8 or 16 bit)"),
    right: UploadFile = File(..., description="right image, same size"),
    left_mask: UploadFile | None = File(None, description="left validity mask, non-zero = valid"),
    right_mask: UploadFile | None = File(None, description="right validity mask, non-zero = valid"),
    format: Literal["zip", "npz"] = Form("zip", description="zip: the four files; npz: arrays + metadata"),
    params: MatchParams = Depends(inputs.match_params),
    settings: Settings = Depends(deps.settings),
    backend: JobBackend = Depends(deps.backend),
):
    work = backend.sync_dir()
    try:
        uploads = {"left": left, "right": right, "left_mask": left_mask, "right_mask": right_mask}
        paths, _ = await run_in_threadpool(inputs.save_uploads, uploads, work / "inputs")
        limits = Limits(settings.sync_max_pixels, settings.worker_memory_mb, "; send it to POST /v1/jobs instead")
        plan = await run_in_threadpool(inputs.plan_match, params, paths, settings, limits)
        shown = inputs.shown_inputs(uploads, {})
        request = inputs.match_request(paths, inputs.ran(params, plan), work / "results", shown)
        try:
            running = backend.run_sync(request, settings.sync_max_pixels, settings.sync_timeout_s)
            meta = await _unless_gone(http, running)
        except ClientGone:
            backend.metrics.task_done("sync", "cancelled", None)
            log.warning("the client of a synchronous match went away; its match was stopped")
            return Response(status_code=499)  # nobody reads it; the access log says so
        except QueueFull as exc:
            raise Problem(
                429,
                "all workers are busy and the queue is full; retry later",
                slug="queue-full",
                headers={"Retry-After": str(exc.retry_after)},
            ) from None
        except TimeoutError:
            raise Problem(
                503,
                f"the match took over {settings.sync_timeout_s:.0f} s; send it to POST /v1/jobs",
                slug="timeout",
                headers={"Retry-After": "1"},
            ) from None
        except TaskFailed as exc:
            backend.metrics.task_done("sync", "failed", None)
            message = with_field_names(str(exc), paths)
            if exc.kind == FailureKind.INPUT:  # the worker names the field: nothing is parsed
                raise Problem(422, message, field=exc.field, slug=exc.code or "invalid-input") from None
            if exc.kind in (FailureKind.INTERNAL, FailureKind.CONFIG):  # deterministic: a retry will not help
                log.error("synchronous match failed: %s", message)
                raise Problem(
                    500, "the match failed on a fault of the service; it is logged", slug=str(exc.kind)
                ) from None
            # the worker died, the server is stopping, or it ran out of memory: may pass on retry
            raise Problem(
                503, f"the match could not run: {message}", slug="worker-failure", headers={"Retry-After": "5"}
            ) from None
        backend.metrics.task_done("sync", "successful", meta.get("timings_s", {}).get("total"), meta)
        if format == "npz":
            body = await run_in_threadpool(bundle.npz_bytes, work / "results")
            return Response(
                body,
                media_type="application/x-npz",
                headers={"Content-Disposition": 'attachment; filename="match.npz"'},
            )
        body = await run_in_threadpool(bundle.zip_bytes, work / "results")
        return Response(
            body, media_type="application/zip", headers={"Content-Disposition": 'attachment; filename="bundle.zip"'}
        )
    finally:
        await run_in_threadpool(shutil.rmtree, work, True)
