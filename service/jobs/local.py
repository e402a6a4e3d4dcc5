"""The local job backend (default): job state in SQLite, matches in a pool of worker processes
on this machine. Nothing else to run: no broker, no database server."""

from __future__ import annotations

import asyncio
import concurrent.futures as cf
import logging
import shutil
import uuid

from service.core.failures import FailureKind
from service.core.metrics import Metrics
from service.errors import with_field_names
from service.jobs.backend import JobBackend, job_max_pixels
from service.jobs.errors import QueueFull, TaskFailed
from service.jobs.pool import Task, WorkerPool
from service.jobs.store import Job, JobStore

log = logging.getLogger("deepsim.jobs")


class LocalBackend(JobBackend):
    def __init__(self, settings, metrics: Metrics):
        super().__init__(settings.data_dir, metrics, job_max_pixels(settings))
        self.max_attempts = settings.max_attempts
        self.store: JobStore = JobStore(self.data_dir / "jobs.sqlite")
        self.pool = WorkerPool(
            int(settings.workers or 1),
            settings.threads_per_worker,
            settings.max_tasks_per_worker,
            settings.queue_size,
            str(settings.models_dir) if settings.models_dir else None,
            settings.log_level,
        )

    # -- lifecycle ----------------------------------------------------------
    def start(self) -> None:
        self.pool.start()
        self.recover()

    def recover(self) -> None:
        """Queue again what a crash or restart interrupted; never leave a job running forever."""
        queued, failed = self.store.recover(self.max_attempts)
        for jid in failed:
            log.warning("job failed after repeated interruptions", extra={"job_id": jid})
        for jid in queued:
            job = self.store.get(jid)
            if job is not None:
                self._submit(job, force=True)
        if queued:
            log.info("jobs queued again after a restart", extra={"count": len(queued)})

    def close(self, grace_s: float) -> None:
        self.pool.shutdown(grace_s)
        self.store.close()

    # -- jobs ---------------------------------------------------------------
    def check_capacity(self) -> None:
        s = self.pool.stats()
        if s["pending"] >= s["queue_size"]:
            raise QueueFull(self.pool.retry_after())

    def create(
        self, job_id: str, params: dict, idempotency_key: str | None, fingerprint: str | None
    ) -> tuple[Job, bool]:
        job, created = self.store.create(params, idempotency_key, fingerprint, job_id=job_id)
        if created:
            try:
                self._submit(job)
            except (QueueFull, TaskFailed):  # queue full or server stopping: not admitted, the key stays free
                self.store.delete(job.id)
                self.remove_files(job.id)
                raise
            log.info("job accepted", extra={"job_id": job.id})
        return job, created

    def _submit(self, job: Job, force: bool = False) -> None:
        jid = job.id
        out = self.results_dir(jid)
        request = dict(job.params["request"], out_dir=str(out))

        def on_start() -> bool:
            if not self.store.mark_running(jid):
                return False
            shutil.rmtree(out, ignore_errors=True)  # a rerun starts from nothing
            out.mkdir(parents=True, exist_ok=True)
            return True

        task = Task(
            id=jid,
            request=request,
            max_pixels=self.max_pixels,
            job_id=jid,
            bundle=True,
            on_start=on_start,
            on_progress=lambda f, stage: self.store.set_progress(jid, 100.0 * f, stage),
        )
        self.pool.submit(task, force=force).add_done_callback(lambda fut: self._finished(jid, fut))

    def _finished(self, jid: str, fut: cf.Future) -> None:
        if fut.cancelled():
            return  # dismissed, or the server is stopping (recovered at the next start)
        exc = fut.exception()
        if exc is None:
            meta = fut.result()
            self.store.finish(jid, "successful", result={"metadata": meta})
            self.metrics.task_done("job", "successful", meta.get("timings_s", {}).get("total"), meta)
            log.info("job successful", extra={"job_id": jid})
            return
        kind = exc.kind if isinstance(exc, TaskFailed) else FailureKind.INTERNAL
        if kind == FailureKind.CANCELLED:
            return
        job = self.store.get(jid)
        if job is None or job.status == "dismissed":
            return
        if kind == FailureKind.STOPPED:
            return  # left running: the next start queues it again
        if kind == FailureKind.DIED and job.attempts < self.max_attempts:
            self.store.requeue(jid, f"{exc}; run again")
            self._submit(self.store.get(jid), force=True)  # type: ignore[arg-type]
            log.warning("job interrupted, queued again", extra={"job_id": jid, "reason": str(exc)})
            return
        message = with_field_names(str(exc), job.params.get("uploads", {}))
        self.store.finish(jid, "failed", error=message)
        self.metrics.task_done("job", "failed", None)
        log.info("job failed", extra={"job_id": jid, "reason": message})

    def dismiss(self, job_id: str) -> bool:
        job = self.store.get(job_id)
        if job is None:
            return False
        self.store.dismiss(job_id)
        self.pool.cancel(job_id)
        self.remove_files(job_id)
        log.info("job dismissed", extra={"job_id": job_id})
        return True

    # -- synchronous --------------------------------------------------------
    async def run_sync(self, request: dict, max_pixels: int, timeout_s: float) -> dict:
        task = Task(id="sync-" + uuid.uuid4().hex, request=request, max_pixels=max_pixels)
        self.pool.submit(task)
        try:
            return await asyncio.wait_for(asyncio.wrap_future(task.future), timeout_s)
        except TimeoutError:
            self.pool.cancel(task.id)
            raise TimeoutError from None
        except (asyncio.CancelledError, cf.CancelledError):
            me = asyncio.current_task()
            if me is not None and me.cancelling():  # the caller gave up (its client went): stop the match
                self.pool.cancel(task.id)
                raise
            raise TaskFailed(FailureKind.STOPPED, "the server is stopping") from None

    # -- health -------------------------------------------------------------
    def stats(self) -> dict:
        return self.pool.stats()

    def readiness(self) -> tuple[str | None, list[str]]:
        stats = self.pool.stats()
        reason = None
        if self.pool.broken:
            reason = f"models cannot be loaded: {self.pool.broken}"
        elif stats["ready"] == 0:
            reason = "no worker has loaded the models yet" if stats["alive"] else "no worker process is running"
        return reason, [m["name"] for m in self.pool.models]
