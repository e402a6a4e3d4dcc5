"""Prometheus metrics of one service process: HTTP traffic, jobs, stages, queue and workers."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

_LATENCY = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60)
_JOB = (0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120, 300, 600, 1800, 3600)


class Metrics:
    def __init__(self) -> None:
        r = self.registry = CollectorRegistry()
        self.requests = Counter(
            "deepsim_http_requests_total", "HTTP requests", ["method", "route", "status"], registry=r
        )
        self.latency = Histogram(
            "deepsim_http_request_duration_seconds",
            "HTTP request latency",
            ["method", "route"],
            buckets=_LATENCY,
            registry=r,
        )
        self.tasks = Counter(
            "deepsim_tasks_total", "Finished matches by kind (job, sync) and outcome", ["kind", "outcome"], registry=r
        )
        self.task_seconds = Histogram(
            "deepsim_task_duration_seconds", "Time a worker spent on one match", ["kind"], buckets=_JOB, registry=r
        )
        self.stage_seconds = Histogram(
            "deepsim_stage_duration_seconds", "Pipeline stage time per match", ["stage"], buckets=_JOB, registry=r
        )
        self.megapixels = Counter("deepsim_megapixels_total", "Left-image megapixels matched", registry=r)
        self.queue_depth = Gauge("deepsim_queue_depth", "Tasks waiting for a worker", registry=r)
        self.workers_busy = Gauge("deepsim_workers_busy", "Workers running a match", registry=r)
        self.workers_ready = Gauge("deepsim_workers_ready", "Workers with models loaded", registry=r)
        self.jobs = Gauge("deepsim_jobs", "Jobs in the store by status", ["status"], registry=r)

    def task_done(self, kind: str, outcome: str, seconds: float | None, meta: dict | None = None) -> None:
        self.tasks.labels(kind, outcome).inc()
        if seconds is not None:
            self.task_seconds.labels(kind).observe(seconds)
        if meta:
            size = meta.get("inputs", {}).get("size", {})
            self.megapixels.inc(size.get("width", 0) * size.get("height", 0) / 1e6)
            for stage, t in meta.get("timings_s", {}).items():
                if stage != "total":
                    self.stage_seconds.labels(stage).observe(t)

    def render(self, pool_stats: dict, job_counts: dict[str, int]) -> bytes:
        self.queue_depth.set(pool_stats["pending"])
        self.workers_busy.set(pool_stats["busy"])
        self.workers_ready.set(pool_stats["ready"])
        for status, n in job_counts.items():
            self.jobs.labels(status).set(n)
        return generate_latest(self.registry)
