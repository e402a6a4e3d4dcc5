"""The job runner: durable jobs from the store to the worker pool and back.

On disk, under the data directory::

    jobs.sqlite             job state
    jobs/<id>/inputs/       uploaded files (path inputs stay where they are)
    jobs/<id>/results/      disparity.tif, similarity.tif, occlusion.tif, metadata.json, bundle.zip
    tmp/                    synchronous matches, removed after the answer
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import shutil
import time
import uuid
from pathlib import Path

from service.api.metrics import Metrics
from service.jobs.pool import QueueFull, Task, TaskFailed, WorkerPool
from service.jobs.store import Job, JobStore

log = logging.getLogger("deepsim.jobs")


class JobRunner:
    def __init__(self, data_dir: Path, pool: WorkerPool, metrics: Metrics, max_pixels: int, max_attempts: int):
        self.data_dir = Path(data_dir)
        (self.data_dir / "jobs").mkdir(parents=True, exist_ok=True)
        self.tmp_dir = self.data_dir / "tmp"
        shutil.rmtree(self.tmp_dir, ignore_errors=True)  # leftovers of synchronous requests
        self.tmp_dir.mkdir(parents=True)
        self.store = JobStore(self.data_dir / "jobs.sqlite")
        self.pool, self.metrics = pool, metrics
        self.max_pixels, self.max_attempts = max_pixels, max_attempts

    def job_dir(self, job_id: str) -> Path:
        return self.data_dir / "jobs" / job_id

    def results_dir(self, job_id: str) -> Path:
        return self.job_dir(job_id) / "results"

    # -- lifecycle ----------------------------------------------------------
    def recover(self) -> None:
        """Queue again what a crash or restart interrupted; never leave a job running forever."""
        queued, failed = self.store.recover(self.max_attempts)
        for jid in failed:
            log.warning("job failed after repeated interruptions", extra={"job": jid})
        for jid in queued:
            job = self.store.get(jid)
            if job is not None:
                self._submit(job, force=True)
        if queued:
            log.info("jobs queued again after a restart", extra={"count": len(queued)})

    def close(self) -> None:
        self.store.close()

    # -- jobs ---------------------------------------------------------------
    def new_job_id(self) -> str:
        return uuid.uuid4().hex

    def check_capacity(self) -> None:
        """Raise QueueFull now rather than after the uploads are stored."""
        s = self.pool.stats()
        if s["pending"] >= s["queue_size"]:
            raise QueueFull(self.pool.retry_after())

    def create(self, job_id: str, params: dict, idempotency_key: str | None, fingerprint: str | None) -> tuple[Job, bool]:
        job, created = self.store.create(params, idempotency_key, fingerprint, job_id=job_id)
        if created:
            try:
                self._submit(job)
            except QueueFull:  # lost a race for the last place: not admitted, the key stays free
                self.store.delete(job.id)
                shutil.rmtree(self.job_dir(job.id), ignore_errors=True)
                raise
            log.info("job accepted", extra={"job": job.id})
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
            id=jid, request=request, max_pixels=self.max_pixels, job_id=jid, bundle=True, on_start=on_start,
            on_progress=lambda f, stage: self.store.set_progress(jid, 100.0 * f, stage),
        )
        started = time.monotonic()
        self.pool.submit(task, force=force).add_done_callback(lambda fut: self._finished(jid, fut, started))

    def _finished(self, jid: str, fut: cf.Future, submitted: float) -> None:
        if fut.cancelled():
            return  # dismissed, or the server is stopping (recovered at the next start)
        exc = fut.exception()
        if exc is None:
            meta = fut.result()
            self.store.finish(jid, "successful", result={"metadata": meta})
            self.metrics.task_done("job", "successful", meta.get("timings_s", {}).get("total"), meta)
            log.info("job successful", extra={"job": jid})
            return
        kind = exc.kind if isinstance(exc, TaskFailed) else "internal"
        if kind == "cancelled":
            return
        job = self.store.get(jid)
        if job is None or job.status == "dismissed":
            return
        if kind == "died" and job.attempts < self.max_attempts and "stopped" not in str(exc):
            self.store.requeue(jid, f"{exc}; run again")
            self._submit(self.store.get(jid), force=True)  # type: ignore[arg-type]
            log.warning("job interrupted, queued again", extra={"job": jid, "reason": str(exc)})
            return
        if kind == "died" and "stopped" in str(exc):
            return  # left running: the next start queues it again
        message = _public(str(exc), job)
        self.store.finish(jid, "failed", error=message)
        self.metrics.task_done("job", "failed", None)
        log.info("job failed", extra={"job": jid, "reason": message})

    def dismiss(self, job_id: str) -> bool:
        """Cancel a queued or running job and remove its files; False if unknown."""
        job = self.store.get(job_id)
        if job is None:
            return False
        self.store.dismiss(job_id)
        self.pool.cancel(job_id)
        shutil.rmtree(self.job_dir(job_id), ignore_errors=True)
        log.info("job dismissed", extra={"job": job_id})
        return True

    # -- synchronous --------------------------------------------------------
    def sync_dir(self) -> Path:
        d = self.tmp_dir / uuid.uuid4().hex
        d.mkdir(parents=True)
        return d

    def submit_sync(self, request: dict, max_pixels: int) -> Task:
        task = Task(id="sync-" + uuid.uuid4().hex, request=request, max_pixels=max_pixels)
        self.pool.submit(task)
        return task


def _public(message: str, job: Job) -> str:
    """Error text with server paths of uploaded files replaced by the form field's name."""
    for fieldname, path in job.params.get("uploads", {}).items():
        message = message.replace(path, fieldname)
    return message
