"""Response bodies of the HTTP API (the OpenAPI schema at /docs is built from them)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, Field

Status = Literal["accepted", "running", "successful", "failed", "dismissed"]


class Link(BaseModel):
    href: str
    rel: str
    type: str | None = None


class JobStatus(BaseModel):
    id: str
    status: Status
    stage: str = Field(description="pipeline stage being run, e.g. 'level 2/4: sgm'")
    progress: float = Field(ge=0, le=100, description="percent, by pipeline stage")
    created: str
    started: str | None = None
    finished: str | None = None
    error: str | None = Field(None, description="why the job failed, or why it is being run again")
    attempts: int = 0
    parameters: dict
    estimate: dict | None = Field(
        None, description="pre-flight estimate: peak_memory_mb, seconds (this service's CPUs), levels"
    )
    ignored: dict[str, str] = Field(
        default_factory=dict, description="request fields that change nothing for the chosen model, with why"
    )
    links: list[Link] = []


class JobList(BaseModel):
    jobs: list[JobStatus]
    total: int
    limit: int
    offset: int
    links: list[Link] = []


class ModelInfo(BaseModel):
    name: str
    architecture: str
    default: bool
    similarities: list[str]
    #: the similarity a request that names none gets
    default_similarity: str = "cosine"
    #: the feature graphs shipped: fp32, and int8 when quantised
    precisions: list[str] = ["fp32"]
    sha256: dict[str, str] = {}
    metadata: dict = {}
    #: per similarity, what a match runs: ``costs`` and ``networks`` (ONNX graphs, with their role)
    runs: dict[str, dict[str, list[str]]] = {}
    #: similarities now spelt as models of their own (similarity -> model); the old spelling still runs
    moved: dict[str, str] = {}


class ModelList(BaseModel):
    models: list[ModelInfo]
    default: str


class Health(BaseModel):
    status: str
    version: str


class Readiness(BaseModel):
    ready: bool
    reason: str | None = None
    workers: dict
    models: list[str]


class ProblemDetails(BaseModel):
    type: str
    title: str
    status: int
    detail: str
    field: str | None = None
    instance: str | None = None


PROBLEM_RESPONSES: dict[int | str, dict[str, Any]] = {
    code: {"model": ProblemDetails, "content": {"application/problem+json": {}}, "description": text}
    for code, text in {
        401: "missing or wrong API key",
        404: "unknown job or file",
        409: "results not ready",
        413: "upload or image too large",
        422: "invalid field",
        429: "queue full (see Retry-After)",
        503: "not ready or timed out (see Retry-After)",
    }.items()
}
