"""The celery backend: job state in Redis, matches on Celery workers on any number of machines.

Every API replica and every worker mounts the same data directory (and input root) at the
same path: inputs and results are files there; Redis holds the queue and the job state.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time

from celery.exceptions import TimeoutError as CeleryTimeoutError
from starlette.concurrency import run_in_threadpool

from service.core.failures import FailureKind
from service.core.metrics import Metrics
from service.jobs.backend import JobBackend, job_max_pixels
from service.jobs.errors import QueueFull, TaskFailed
from service.jobs.redis_store import RedisJobStore
from service.jobs.store import Job

log = logging.getLogger("deepsim.jobs")
_PING_EVERY_S = 5.0


class CeleryBackend(JobBackend):
    def __init__(self, settings, metrics: Metrics):
        super().__init__(settings.data_dir, metrics, job_max_pixels(settings))
        from service.jobs import celery_app

        self.settings = settings
        self.app = celery_app.make_celery(settings)
        self.queue = celery_app.QUEUE
        self.store: RedisJobStore = RedisJobStore(settings.redis_url, settings.redis_prefix)
        self._workers: list[str] = []
        self._ping_error: str | None = "workers not asked yet"
        self._ping_at = 0.0
        self._lock = threading.Lock()

    def start(self) -> None:
        try:
            self.store.ping()
        except Exception as exc:  # not fatal: readiness says so until Redis answers
            log.error("Redis does not answer", extra={"url": self.settings.redis_url, "reason": str(exc)})

    def close(self, grace_s: float) -> None:
        self.store.close()

    # -- jobs ---------------------------------------------------------------
    def _depth(self) -> int:
        return int(self.store.r.llen(self.queue))

    def retry_after(self) -> int:
        return max(1, min(60, self._depth() // max(1, len(self._workers)) + 1))

    def check_capacity(self) -> None:
        if self._depth() >= self.settings.queue_size:
            raise QueueFull(self.retry_after())

    def create(
        self, job_id: str, params: dict, idempotency_key: str | None, fingerprint: str | None
    ) -> tuple[Job, bool]:
        job, created = self.store.create(params, idempotency_key, fingerprint, job_id=job_id)
        if created:
            try:
                self.app.send_task("deepsim.run_job", args=[job.id], task_id=job.id, queue=self.queue)
            except Exception:
                self.store.delete(job.id)  # not queued: not admitted, the key stays free
                raise
            log.info("job accepted", extra={"job_id": job.id})
        return job, created

    def dismiss(self, job_id: str) -> bool:
        if self.store.get(job_id) is None:
            return False
        self.store.dismiss(job_id)  # a queued task sees it and does nothing
        self.app.control.revoke(job_id, terminate=True, signal="SIGKILL")
        self.remove_files(job_id)
        log.info("job dismissed", extra={"job_id": job_id})
        return True

    async def run_sync(self, request: dict, max_pixels: int, timeout_s: float) -> dict:
        self.check_capacity()
        result = self.app.send_task("deepsim.match_sync", args=[request, max_pixels], queue=self.queue)
        try:
            answer = await run_in_threadpool(result.get, timeout=timeout_s, propagate=False)
        except asyncio.CancelledError:  # the caller gave up (its client went): stop the match
            self.app.control.revoke(result.id, terminate=True, signal="SIGKILL")
            raise
        except Exception as exc:
            self.app.control.revoke(result.id, terminate=True, signal="SIGKILL")
            if isinstance(exc, (CeleryTimeoutError, TimeoutError)):
                raise TimeoutError from None
            raise TaskFailed(FailureKind.DIED, f"{type(exc).__name__}: {exc}") from None
        finally:
            result.forget()
        if not isinstance(answer, dict):
            raise TaskFailed(FailureKind.DIED, f"the worker answered {answer!r}")
        if not answer.get("ok"):
            raise TaskFailed(
                answer.get("kind", FailureKind.INTERNAL),
                answer.get("message", "failed"),
                answer.get("field"),
                answer.get("code"),
            )
        return answer["meta"]

    # -- health -------------------------------------------------------------
    def _ping(self) -> None:
        with self._lock:
            if time.monotonic() - self._ping_at < _PING_EVERY_S:
                return
            self._ping_at = time.monotonic()
        try:
            self.store.ping()
            replies = self.app.control.ping(timeout=1.0)
            self._workers = sorted(name for r in replies for name in r)
            self._ping_error = None if self._workers else "no Celery worker answers"
        except Exception as exc:
            self._workers = []
            self._ping_error = f"Redis or the workers do not answer: {type(exc).__name__}: {exc}"

    def stats(self) -> dict:
        self._ping()
        try:
            pending, busy = self._depth(), self.store.counts()["running"]
        except Exception:
            pending, busy = 0, 0
        return {
            "backend": "celery",
            "workers": len(self._workers),
            "alive": len(self._workers),
            "ready": len(self._workers),
            "busy": busy,
            "pending": pending,
            "queue_size": self.settings.queue_size,
            "queue_full": pending >= self.settings.queue_size,
            "names": self._workers,
        }

    def readiness(self) -> tuple[str | None, list[str]]:
        self._ping()
        from service.inference import registry

        return self._ping_error, sorted(registry.discover())
