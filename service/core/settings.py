"""Service settings from the environment (prefix ``DEEPSIM_``), with embedded defaults so that
``deepsim serve`` runs with no configuration at all."""

from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


def _cpus() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


class Settings(BaseSettings):
    """Every field reads ``DEEPSIM_<NAME>``, e.g. ``DEEPSIM_PORT=8080``."""

    model_config = SettingsConfigDict(env_prefix="DEEPSIM_", extra="ignore")

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    #: service state: jobs.sqlite, job inputs and results
    data_dir: Path = Path("deepsim-data")
    #: root under which jobs may name input files by path; none: path inputs refused
    input_root: Path | None = None
    #: shipped ONNX models and their cards (default: the repository's models/)
    models_dir: Path | None = None
    #: CPU threads the whole service may use; split among the workers
    cpu_budget: int = Field(default_factory=_cpus, ge=1)
    #: worker processes (default: one per two CPUs of the budget, at least one)
    workers: int | None = Field(None, ge=1)
    #: a worker is replaced by a fresh process after this many tasks
    max_tasks_per_worker: int = Field(50, ge=1)
    #: tasks waiting for a worker (jobs and synchronous matches); beyond it 429
    queue_size: int = Field(32, ge=1)
    #: largest synchronous pair, pixels per image; larger ones are sent to /v1/jobs (413)
    sync_max_pixels: int = Field(4_000_000, ge=1)
    #: memory one worker may use for a match (MiB): a job whose pre-flight estimate is larger is
    #: refused with 413 before it is queued, instead of being killed
    worker_memory_mb: int = Field(6144, ge=256)
    #: temporary disk (MiB) a match may fill with the costs of a level cut into strips, so that
    #: they are computed once (``MatchConfig.cost_cache_mb``); 0 computes them twice
    cost_cache_mb: float = Field(8192.0, ge=0)
    #: largest job pair, pixels per image (checked from the header, before decoding); default:
    #: what ``worker_memory_mb`` can hold (``service.pipeline.memory.max_pixels_for``)
    max_pixels: int | None = Field(None, ge=1)
    #: largest request body, bytes, counted while streaming
    max_upload_bytes: int = Field(2 * 1024**3, ge=1)
    #: a synchronous match taking longer is cancelled (503, retry as a job)
    sync_timeout_s: float = Field(300.0, gt=0)
    #: a request whose body stops arriving for this long is answered 408 and closed (a slow or
    #: stalled client must not hold a connection)
    body_idle_timeout_s: float = Field(20.0, gt=0)
    #: seconds an idle keep-alive connection stays open (uvicorn's ``timeout_keep_alive``)
    keep_alive_s: float = Field(5.0, gt=0)
    #: connections served at once; more are answered 503 by uvicorn (None: no limit)
    max_connections: int | None = Field(None, ge=1)
    #: largest request head (request line and headers), bytes (uvicorn's h11 limit)
    max_header_bytes: int = Field(16 * 1024, ge=1024)
    #: finished jobs (their files and records) are removed this many hours after they ended;
    #: None keeps them for ever
    retention_hours: float | None = Field(168.0, gt=0)
    #: how often the service looks for jobs past their retention, seconds
    retention_sweep_s: float = Field(600.0, gt=0)
    #: runs of a job interrupted by a crash or restart before it is marked failed
    max_attempts: int = Field(2, ge=1)
    #: when set, every route except /healthz and /readyz needs the header X-API-Key
    api_key: SecretStr | None = None
    #: seconds a stopping server waits for running tasks before killing them
    shutdown_grace_s: float = Field(30.0, ge=0)
    log_level: str = "INFO"
    #: where numba keeps its compiled kernels (``NUMBA_CACHE_DIR`` wins when set); default:
    #: beside the package, or numba's per-user folder where that is read-only
    kernel_cache_dir: Path | None = None

    #: job backend: local (SQLite + worker processes here) or celery (Redis + Celery workers anywhere)
    backend: Literal["local", "celery"] = "local"
    #: Redis for the celery backend: broker, job state, synchronous results
    redis_url: str = "redis://127.0.0.1:6379/0"
    #: key prefix in Redis, to share one Redis between installations
    redis_prefix: str = "deepsim:"
    #: a job running longer is stopped and failed (celery backend)
    job_time_limit_s: float = Field(3 * 3600.0, gt=0)
    #: seconds before an unacknowledged job is given to another worker; must exceed the longest job
    visibility_timeout_s: float | None = Field(None, gt=0)
    #: a Celery worker process is replaced once its resident memory passes this (MiB)
    worker_max_memory_mb: int = Field(6144, ge=64)

    @field_validator("retention_hours", mode="before")
    @classmethod
    def _forever(cls, v: object) -> object:
        """An empty value, ``off`` or ``none``: keep finished jobs for ever."""
        return None if isinstance(v, str) and v.strip().lower() in ("", "off", "none") else v

    @model_validator(mode="after")
    def _derived(self) -> Settings:
        if self.workers is None:
            self.workers = max(1, self.cpu_budget // 2)
        if self.api_key is not None and not self.api_key.get_secret_value():
            self.api_key = None
        if self.visibility_timeout_s is None:
            self.visibility_timeout_s = self.job_time_limit_s + 600.0
        return self

    @property
    def threads_per_worker(self) -> int:
        return max(1, self.cpu_budget // int(self.workers or 1))


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    return Settings()
