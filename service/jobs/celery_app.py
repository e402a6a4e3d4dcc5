"""The Celery application and its tasks (celery backend).

Settings for minutes-long jobs: late acknowledgement and re-delivery when a worker dies
(``task_acks_late``, ``task_reject_on_worker_lost``), one job per worker process at a time
(``worker_prefetch_multiplier=1``), hard and soft time limits, worker processes recycled after
N tasks or past a resident-memory limit, and a Redis visibility timeout longer than the
longest job (an unacknowledged job is given to another worker only after it).

Run a worker with ``deepsim worker`` (same image, same settings as the API). The application
is built on first use (``get_app()``, or the module attribute ``app`` that ``celery -A
service.jobs.celery_app:app`` reads), not at import, so importing this module reads no settings.
"""

from __future__ import annotations

import logging
import os
import shutil
from functools import lru_cache
from pathlib import Path

from celery import Celery, signals
from celery.exceptions import SoftTimeLimitExceeded

from service.core.settings import get_settings

QUEUE = "deepsim"
log = logging.getLogger("deepsim.worker")


def make_celery(settings) -> Celery:
    app = Celery("deepsim", broker=settings.redis_url, backend=settings.redis_url)
    app.conf.update(
        task_default_queue=QUEUE,
        task_serializer="json",
        result_serializer="json",
        accept_content=["json"],
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        task_time_limit=settings.job_time_limit_s,
        task_soft_time_limit=max(1.0, settings.job_time_limit_s - 30.0),
        worker_max_tasks_per_child=settings.max_tasks_per_worker,
        worker_max_memory_per_child=settings.worker_max_memory_mb * 1024,  # KiB
        # look for unacknowledged jobs past their visibility timeout every few seconds (kombu's own
        # default scans every 100 s)
        broker_transport_options={
            "visibility_timeout": settings.visibility_timeout_s,
            "unacked_restore_interval": max(1.0, min(60.0, settings.visibility_timeout_s / 5.0)),
            "unacked_restore_throttle": 1,
        },
        result_backend_transport_options={"visibility_timeout": settings.visibility_timeout_s},
        result_expires=3600,
        task_ignore_result=True,
        worker_hijack_root_logger=False,
        worker_send_task_events=False,
        broker_connection_retry_on_startup=True,
        worker_cancel_long_running_tasks_on_connection_loss=False,
    )
    app.task(
        name="deepsim.run_job",
        bind=True,
        acks_late=True,
        reject_on_worker_lost=True,
        ignore_result=True,
        max_retries=20,
    )(run_job)
    app.task(name="deepsim.match_sync", acks_late=False, ignore_result=False)(match_sync)
    return app


@lru_cache(maxsize=1)
def get_app() -> Celery:
    """The worker's Celery application, from the settings (built once)."""
    return make_celery(get_settings())


def __getattr__(name: str):
    if name == "app":
        return get_app()
    raise AttributeError(name)


@lru_cache(maxsize=1)
def _store():
    from service.jobs.redis_store import RedisJobStore

    s = get_settings()
    return RedisJobStore(s.redis_url, s.redis_prefix)


@signals.setup_logging.connect
def _logging(**_):
    from service.core import logs

    logs.configure(get_settings().log_level)
    for noisy in ("celery.app.trace", "celery.worker.strategy"):  # our own lines say start and end
        logging.getLogger(noisy).setLevel(logging.WARNING)


@signals.worker_process_init.connect
def _warm_kernels(**_):
    """Each worker process loads (or compiles) the numba kernels before its first task."""
    from service.pipeline.kernels import warmup

    warmup()


@signals.task_prerun.connect
def _job_context(task_id=None, task=None, args=None, **_):
    from service.core import logs

    logs.job_id.set(args[0] if task is not None and task.name == "deepsim.run_job" and args else None)


def _progress(job_id: str | None):
    import time

    last_time, last_stage = [0.0], [""]

    def show(fraction: float, stage: str) -> None:
        now = time.monotonic()
        if job_id and (stage != last_stage[0] or now - last_time[0] > 0.5):
            last_time[0], last_stage[0] = now, stage
            _store().set_progress(job_id, 100.0 * fraction, stage)

    return show


def run_job(self, job_id: str) -> None:
    """Run one durable job; a re-delivered job (its worker died) runs again until max_attempts."""
    from service.core.failures import FailureKind, describe
    from service.core.request import MatchRequest
    from service.errors import with_field_names
    from service.io.bundle import write_zip
    from service.jobs.backend import job_max_pixels
    from service.run import run_match

    settings, store = get_settings(), _store()
    job = store.get(job_id)
    if job is None:  # the API records the job before queuing it; a missing job was refused meanwhile
        return
    if job.status in ("successful", "failed", "dismissed"):
        return
    if job.status == "running":  # re-delivered: the worker running it died
        if job.attempts >= settings.max_attempts:
            store.finish(job_id, "failed", error=f"its worker was lost {job.attempts} time(s); not retried")
            log.warning("job failed after lost workers", extra={"job_id": job_id})
            return
        store.requeue(job_id, "its worker was lost; run again")
        log.warning("job re-delivered after a lost worker", extra={"job_id": job_id})
    if not store.mark_running(job_id):
        return
    out = Path(settings.data_dir) / "jobs" / job_id / "results"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    request = dict(job.params["request"], out_dir=str(out))
    log.info("match started", extra={"task": job_id, "pid": os.getpid()})
    try:
        meta = run_match(
            MatchRequest.model_validate(request), progress=_progress(job_id), max_pixels=job_max_pixels(settings)
        )
        write_zip(out)
    except SoftTimeLimitExceeded:
        store.finish(
            job_id, "failed", error=f"took longer than DEEPSIM_JOB_TIME_LIMIT_S={settings.job_time_limit_s:.0f} s"
        )
        return
    except Exception as exc:
        failure = describe(exc)
        if failure.kind == FailureKind.INTERNAL:
            log.exception("job failed")
        message = failure.message
        if failure.kind == FailureKind.INPUT:
            message = with_field_names(message, job.params.get("uploads", {}))
        store.finish(job_id, "failed", error=message)
        return
    if store.finish(job_id, "successful", result={"metadata": meta}):
        log.info("match done", extra={"task": job_id, "seconds": meta["timings_s"].get("total")})


def match_sync(request: dict, max_pixels: int) -> dict:
    """A synchronous match for POST /v1/match; the answer goes back through the result backend."""
    from service.core.failures import FailureKind, describe
    from service.core.request import FILE_FIELDS, MatchRequest
    from service.run import run_match

    try:
        return {"ok": True, "meta": run_match(MatchRequest.model_validate(request), max_pixels=max_pixels)}
    except Exception as exc:
        failure = describe(exc, {f: request.get(f) for f in FILE_FIELDS})
        if failure.kind == FailureKind.INTERNAL:
            log.exception("synchronous match failed")
        return {
            "ok": False,
            "kind": failure.kind.value,
            "message": failure.message,
            "field": failure.field,
            "code": failure.code,
        }
