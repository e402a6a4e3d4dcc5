"""Durable asynchronous jobs: submit, follow, list, download results, cancel."""

from __future__ import annotations

import shutil
from typing import Annotated

from fastapi import APIRouter, Depends, File, Form, Header, Query, Request, UploadFile
from fastapi.responses import FileResponse, JSONResponse
from starlette.concurrency import run_in_threadpool
from starlette.responses import MalformedRangeHeader, RangeNotSatisfiable

from service.api import deps, inputs
from service.api.problems import Problem
from service.api.schemas import PROBLEM_RESPONSES, JobList, JobStatus, Link, Status
from service.core.request import MatchParams
from service.core.settings import Settings
from service.io.bundle import FILES, PREVIEW
from service.jobs.backend import JobBackend
from service.jobs.errors import QueueFull, TaskFailed
from service.jobs.store import IdempotencyConflict, Job
from service.plan import Limits

router = APIRouter(tags=["jobs"])
RESULT_FILES = (*FILES, PREVIEW, "bundle.zip")
_MEDIA = {".tif": "image/tiff", ".json": "application/json", ".zip": "application/zip", ".png": "image/png"}


def _status(job: Job) -> JobStatus:
    base = f"/v1/jobs/{job.id}"
    links = [Link(href=base, rel="self", type="application/json")]
    if job.status == "successful":
        links += [
            Link(href=f"{base}/results/{name}", rel="results", type=_MEDIA["." + name.rsplit(".", 1)[1]])
            for name in RESULT_FILES
        ]
    return JobStatus(
        id=job.id,
        status=job.status,
        stage=job.stage,
        progress=job.progress,
        created=job.created,
        started=job.started,
        finished=job.finished,
        error=job.error,
        attempts=job.attempts,
        parameters=dict(job.params.get("parameters", {})),
        estimate=job.params.get("estimate"),
        ignored=job.params.get("ignored") or {},
        links=links,
    )


def _key_conflict() -> Problem:
    return Problem(
        409,
        "this Idempotency-Key was used for a different request",
        field="Idempotency-Key",
        slug="idempotency-conflict",
    )


def _queue_full(exc: QueueFull) -> Problem:
    return Problem(
        429, "the job queue is full; retry later", slug="queue-full", headers={"Retry-After": str(exc.retry_after)}
    )


def _get(backend: JobBackend, job_id: str) -> Job:
    job = backend.store.get(job_id)
    if job is None:
        raise Problem(404, f"no job {job_id!r}", field="job_id", slug="unknown-job")
    return job


@router.post(
    "/v1/jobs",
    status_code=202,
    response_model=JobStatus,
    summary="submit a pair of any size",
    responses={
        200: {"model": JobStatus, "description": "a retried POST: the job of this Idempotency-Key"},
        409: PROBLEM_RESPONSES[409],
        **{k: v for k, v in PROBLEM_RESPONSES.items() if k != 409},
    },
)
async def submit_job(
    left: UploadFile | None = File(None, description="left image upload (or left_path)"),
    right: UploadFile | None = File(None, description="right image upload (or right_path)"),
    left_mask: UploadFile | None = File(None),
    right_mask: UploadFile | None = File(None),
    left_path: str | None = Form(None, description="left image, relative to the server's data root"),
    right_path: str | None = Form(None),
    left_mask_path: str | None = Form(None),
    right_mask_path: str | None = Form(None),
    idempotency_key: Annotated[
        str | None, Header(max_length=200, description="a retried POST with the same key returns the same job")
    ] = None,
    params: MatchParams = Depends(inputs.match_params),
    settings: Settings = Depends(deps.settings),
    backend: JobBackend = Depends(deps.backend),
):
    uploads = {"left": left, "right": right, "left_mask": left_mask, "right_mask": right_mask}
    path_fields = {"left": left_path, "right": right_path, "left_mask": left_mask_path, "right_mask": right_mask_path}
    for field in inputs.IMAGE_FIELDS:
        if uploads[field] is not None and path_fields[field] is not None:
            raise Problem(422, f"give {field} as an upload or as {field}_path, not both", field=field)
    for field in ("left", "right"):
        if uploads[field] is None and path_fields[field] is None:
            raise Problem(422, f"{field} is missing: upload it or give {field}_path", field=field)
    if idempotency_key:
        existing = backend.store.by_key(idempotency_key)
        if existing is not None:
            content = await run_in_threadpool(inputs.hash_uploads, uploads)
            fp = inputs.fingerprint(params, content, {f: p for f, p in path_fields.items() if p})
            if existing.fingerprint not in (None, fp):
                raise _key_conflict()
            return _replay(existing)
    try:
        backend.check_capacity()
    except QueueFull as exc:
        raise _queue_full(exc) from None
    paths = {f: inputs.resolve_path(settings.input_root, p, f"{f}_path") for f, p in path_fields.items() if p}
    job_id = backend.new_job_id()
    job_dir = backend.job_dir(job_id)
    try:
        saved, content = await run_in_threadpool(
            inputs.save_uploads, {f: u for f, u in uploads.items() if u is not None}, job_dir / "inputs"
        )
        paths.update(saved)
        limits = Limits(backend.max_pixels, settings.worker_memory_mb)
        plan = await run_in_threadpool(inputs.plan_match, params, paths, settings, limits)
        shown = inputs.shown_inputs(uploads, path_fields)
        runs = inputs.ran(params, plan)
        request = inputs.match_request(paths, runs, backend.results_dir(job_id), shown)
        stored = {
            "request": request,
            "uploads": {f: str(p) for f, p in saved.items()},
            "estimate": plan.estimate,
            "parameters": {**runs.model_dump(mode="json"), "inputs": shown},
            "ignored": plan.ignored,
        }
        fp = inputs.fingerprint(params, content, {f: p for f, p in path_fields.items() if p})
        try:
            job, created = backend.create(job_id, stored, idempotency_key, fp)
        except IdempotencyConflict:
            raise _key_conflict() from None
        except QueueFull as exc:
            raise _queue_full(exc) from None
        except TaskFailed:
            raise Problem(503, "the server is stopping; retry", slug="stopping", headers={"Retry-After": "5"}) from None
    except BaseException:
        await run_in_threadpool(shutil.rmtree, job_dir, True)
        raise
    if not created:  # lost a race with the same key
        await run_in_threadpool(shutil.rmtree, job_dir, True)
        return _replay(job)
    return JSONResponse(_status(job).model_dump(), status_code=202, headers={"Location": f"/v1/jobs/{job.id}"})


def _replay(job: Job) -> JSONResponse:
    return JSONResponse(
        _status(job).model_dump(),
        status_code=200,
        headers={"Location": f"/v1/jobs/{job.id}", "Idempotent-Replayed": "true"},
    )


@router.get("/v1/jobs", response_model=JobList, summary="jobs, newest first", responses=PROBLEM_RESPONSES)
def list_jobs(
    request: Request,
    limit: int = Query(20, ge=1, le=500),
    offset: int = Query(0, ge=0, le=10**9),
    status: Status | None = Query(None),
    backend: JobBackend = Depends(deps.backend),
) -> JobList:
    jobs, total = backend.store.list(limit, offset, status)
    links = []
    extra = f"&status={status}" if status else ""
    if offset + limit < total:
        links.append(Link(href=f"/v1/jobs?limit={limit}&offset={offset + limit}{extra}", rel="next"))
    if offset > 0:
        links.append(Link(href=f"/v1/jobs?limit={limit}&offset={max(0, offset - limit)}{extra}", rel="prev"))
    return JobList(jobs=[_status(j) for j in jobs], total=total, limit=limit, offset=offset, links=links)


@router.get(
    "/v1/jobs/{job_id}", response_model=JobStatus, summary="status and progress of a job", responses=PROBLEM_RESPONSES
)
def get_job(job_id: str, backend: JobBackend = Depends(deps.backend)) -> JobStatus:
    return _status(_get(backend, job_id))


@router.get(
    "/v1/jobs/{job_id}/results/{name}",
    summary="one result file, or bundle.zip (Range requests work)",
    response_class=FileResponse,
    responses={
        200: {"content": {"image/tiff": {}, "application/json": {}, "application/zip": {}, "image/png": {}}},
        **PROBLEM_RESPONSES,
    },
)
def get_result(job_id: str, name: str, request: Request, backend: JobBackend = Depends(deps.backend)):
    if name not in RESULT_FILES:
        raise Problem(
            404, f"no result {name!r}; results are {', '.join(RESULT_FILES)}", field="name", slug="unknown-result"
        )
    job = _get(backend, job_id)
    if job.status == "dismissed":
        raise Problem(
            410, f"job {job_id} was cancelled and its files removed", slug="results-gone", job_status=job.status
        )
    if job.status != "successful":
        raise Problem(
            409,
            f"job {job_id} is {job.status}; results exist once it is successful",
            slug="results-not-ready",
            job_status=job.status,
        )
    path = backend.results_dir(job_id) / name
    if not path.is_file():
        raise Problem(404, f"result {name} of job {job_id} is missing on disk", field="name", slug="missing-result")
    _check_range(request, path.stat().st_size)
    inline = "inline" if path.suffix == ".png" else "attachment"
    return FileResponse(
        path, media_type=_MEDIA[path.suffix], filename=f"{job_id}-{name}", content_disposition_type=inline
    )


def _check_range(request: Request, size: int) -> None:
    """A Range header the file response would refuse, refused here as problem+json: 416 (with
    ``Content-Range: bytes */SIZE``) for a range past the end, 400 for one that does not parse
    (starlette answers both with a plain-text or empty body). With If-Range the file response
    decides (a stale If-Range gets the whole file)."""
    header = request.headers.get("range")
    if header is None or "if-range" in request.headers:
        return
    try:
        FileResponse._parse_range_header(header, size)
    except MalformedRangeHeader as exc:
        why = getattr(exc, "content", "") or "it does not parse"
        raise Problem(400, f"bad Range header {header!r}: {why}", field="Range", slug="bad-range") from None
    except RangeNotSatisfiable:
        raise Problem(
            416,
            f"Range {header!r} starts at or past the end of the file ({size} bytes)",
            field="Range",
            slug="range-not-satisfiable",
            headers={"Content-Range": f"bytes */{size}"},
        ) from None


@router.delete(
    "/v1/jobs/{job_id}",
    response_model=JobStatus,
    summary="cancel a job and remove its files",
    responses=PROBLEM_RESPONSES,
)
async def delete_job(job_id: str, backend: JobBackend = Depends(deps.backend)) -> JobStatus:
    _get(backend, job_id)
    await run_in_threadpool(backend.dismiss, job_id)
    return _status(_get(backend, job_id))
