"""POST /v1/match: a small pair matched while the client waits; answers the ZIP (or NPZ)."""

from __future__ import annotations

import shutil
from typing import Literal

from fastapi import APIRouter, Depends, File, Form, UploadFile
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from service.api import deps, inputs
from service.api.problems import Problem
from service.api.schemas import PROBLEM_RESPONSES
from service.core.request import MatchParams
from service.core.settings import Settings
from service.errors import with_field_names
from service.io import bundle
from service.jobs.backend import JobBackend
from service.jobs.errors import QueueFull, TaskFailed

router = APIRouter(tags=["match"])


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
        hint = "; send it to POST /v1/jobs instead"
        _, width = await run_in_threadpool(inputs.check_images, paths, settings.sync_max_pixels, hint)
        inputs.check_range(params, width)
        request = inputs.match_request(paths, params, work / "results")
        try:
            meta = await backend.run_sync(request, settings.sync_max_pixels, settings.sync_timeout_s)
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
            if exc.kind == "input":
                field = next((f for f in paths if message.startswith(f + ":")), None)
                raise Problem(422, message, field=field, slug="invalid-input") from None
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
