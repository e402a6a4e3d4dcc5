"""The job backend interface the HTTP routes use, and the factory choosing one from settings.

Two implementations: ``local`` (default: SQLite store and a pool of worker processes on this
machine, ``service.jobs.local``) and ``celery`` (Redis store and Celery workers on any number
of machines sharing the data directory, ``service.jobs.celery_backend``).

On disk, under the (shared) data directory::

    jobs.sqlite             job state (local backend only)
    jobs/<id>/inputs/       uploaded files (path inputs stay where they are)
    jobs/<id>/results/      disparity.tif, similarity.tif, occlusion.tif, metadata.json, bundle.zip
    tmp/<uuid>/             synchronous matches, removed after the answer
"""

from __future__ import annotations

import datetime as _dt
import shutil
import time
import uuid
from abc import ABC, abstractmethod
from pathlib import Path

from service.core.metrics import Metrics
from service.jobs.store import Job, Store

#: the states a job ends in; only such jobs are swept (``JobBackend.sweep``)
FINISHED = ("successful", "failed", "dismissed")


def job_max_pixels(settings) -> int:
    """Pixels per image a job may have: ``DEEPSIM_MAX_PIXELS``, else what the worker memory holds."""
    from service.pipeline.memory import max_pixels_for

    return int(settings.max_pixels or max_pixels_for(settings.worker_memory_mb))


#: synchronous work folders older than this are leftovers of a crash
_STALE_TMP_S = 6 * 3600


class JobBackend(ABC):
    """What the routes need: a job store, admission, cancellation, synchronous runs, health."""

    store: Store

    def __init__(self, data_dir: Path, metrics: Metrics, max_pixels: int):
        self.data_dir = Path(data_dir)
        (self.data_dir / "jobs").mkdir(parents=True, exist_ok=True)
        self.tmp_dir = self.data_dir / "tmp"
        self.tmp_dir.mkdir(parents=True, exist_ok=True)
        now = time.time()
        for child in self.tmp_dir.iterdir():  # other replicas may share tmp/: only stale leftovers go
            try:
                if now - child.stat().st_mtime <= _STALE_TMP_S:
                    continue
                if child.is_dir():
                    shutil.rmtree(child, ignore_errors=True)
                else:
                    child.unlink()
            except FileNotFoundError:
                pass
        self.metrics, self.max_pixels = metrics, max_pixels

    # -- paths --------------------------------------------------------------
    def new_job_id(self) -> str:
        return uuid.uuid4().hex

    def job_dir(self, job_id: str) -> Path:
        return self.data_dir / "jobs" / job_id

    def results_dir(self, job_id: str) -> Path:
        return self.job_dir(job_id) / "results"

    def sync_dir(self) -> Path:
        d = self.tmp_dir / uuid.uuid4().hex
        d.mkdir(parents=True)
        return d

    def remove_files(self, job_id: str) -> None:
        shutil.rmtree(self.job_dir(job_id), ignore_errors=True)

    def sweep(self, max_age_s: float, now: _dt.datetime | None = None) -> list[str]:
        """Remove the jobs that finished (successful, failed or dismissed) more than
        ``max_age_s`` seconds ago: their files and their record (their id then answers 404).
        Running and queued jobs are never touched. Returns the ids removed."""
        cutoff = (now or _dt.datetime.now(_dt.UTC)) - _dt.timedelta(seconds=max_age_s)
        old: list[str] = []
        for status in FINISHED:
            offset = 0
            while True:
                page, total = self.store.list(limit=200, offset=offset, status=status)
                old += [j.id for j in page if j.finished and _dt.datetime.fromisoformat(j.finished) < cutoff]
                offset += len(page)
                if not page or offset >= total:
                    break
        for job_id in old:
            self.remove_files(job_id)
            self.store.delete(job_id)
        return old

    # -- lifecycle ----------------------------------------------------------
    @abstractmethod
    def start(self) -> None: ...

    @abstractmethod
    def close(self, grace_s: float) -> None: ...

    # -- jobs ---------------------------------------------------------------
    @abstractmethod
    def check_capacity(self) -> None:
        """Raise QueueFull when no job may be admitted now."""

    @abstractmethod
    def create(
        self, job_id: str, params: dict, idempotency_key: str | None, fingerprint: str | None
    ) -> tuple[Job, bool]:
        """Record and queue a job; with a known key return that job (created False)."""

    @abstractmethod
    def dismiss(self, job_id: str) -> bool:
        """Cancel a queued or running job and remove its files; False if unknown."""

    @abstractmethod
    async def run_sync(self, request: dict, max_pixels: int, timeout_s: float) -> dict:
        """Match now and return the metadata; raises QueueFull, TaskFailed or TimeoutError."""

    # -- health -------------------------------------------------------------
    @abstractmethod
    def stats(self) -> dict:
        """workers, ready, busy, pending, queue_size (and backend specifics)."""

    @abstractmethod
    def readiness(self) -> tuple[str | None, list[str]]:
        """(reason not ready or None, names of the models the workers loaded)."""


def create_backend(settings, metrics: Metrics) -> JobBackend:
    if settings.backend == "celery":
        from service.jobs.celery_backend import CeleryBackend

        return CeleryBackend(settings, metrics)
    from service.jobs.local import LocalBackend

    return LocalBackend(settings, metrics)
