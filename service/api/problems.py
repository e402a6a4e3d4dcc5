"""Errors as RFC 9457 problem details (``application/problem+json``), never a bare 500."""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.core.request import field_error

log = logging.getLogger("deepsim.api")
MEDIA_TYPE = "application/problem+json"
_TITLES = {
    400: "Bad request",
    401: "Unauthorized",
    404: "Not found",
    405: "Method not allowed",
    409: "Conflict",
    410: "Gone",
    413: "Content too large",
    415: "Unsupported media type",
    416: "Range not satisfiable",
    422: "Unprocessable content",
    429: "Too many requests",
    500: "Internal server error",
    503: "Service unavailable",
}


class Problem(Exception):
    """Raise from any route: becomes a problem+json answer. ``field`` names the faulty input."""

    def __init__(
        self,
        status: int,
        detail: str,
        field: str | None = None,
        slug: str | None = None,
        headers: dict[str, str] | None = None,
        **extra,
    ):
        super().__init__(detail)
        self.status, self.detail, self.field, self.headers, self.extra = status, detail, field, headers, extra
        self.slug = slug or _TITLES.get(status, "error").lower().replace(" ", "-")


def problem_response(
    status: int,
    detail: str,
    field: str | None = None,
    slug: str | None = None,
    headers: dict[str, str] | None = None,
    instance: str | None = None,
    errors: list[dict] | None = None,
    **extra,
) -> JSONResponse:
    body = {
        "type": f"tag:deepsim,2026:problem:{slug or _TITLES.get(status, 'error').lower().replace(' ', '-')}",
        "title": _TITLES.get(status, "Error"),
        "status": status,
        "detail": detail,
    }
    if instance:
        body["instance"] = instance
    if field:
        body["field"] = field
    if errors:
        body["errors"] = errors
    body.update(extra)
    return JSONResponse(body, status_code=status, headers=headers, media_type=MEDIA_TYPE)


def _field_name(loc: tuple) -> str:
    parts = [str(p) for p in loc if p not in ("body", "query", "path", "header", "form")]
    return ".".join(parts) or "body"


def install(app: FastAPI) -> None:
    @app.exception_handler(Problem)
    async def _problem(request: Request, exc: Problem):
        return problem_response(
            exc.status, exc.detail, exc.field, exc.slug, exc.headers, instance=request.url.path, **exc.extra
        )

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        errors, codes = [], []
        for e in exc.errors():
            fe = field_error(e)
            errors.append({"field": fe.field or _field_name(tuple(e.get("loc", ()))), "reason": fe.message})
            codes.append(fe.code)
        detail = "; ".join(e["reason"] for e in errors)
        return problem_response(
            422,
            detail,
            errors[0]["field"] if errors else None,
            (codes[0] if codes else None) or "invalid-field",
            instance=request.url.path,
            errors=errors,
        )

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        if exc.status_code == 400 and "parsing the body" in detail:
            detail = "the request body is not a valid multipart form (send multipart/form-data)"
        return problem_response(
            exc.status_code, detail, headers=getattr(exc, "headers", None), instance=request.url.path
        )

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception):
        log.exception("unhandled error")
        return problem_response(
            500, f"internal error ({type(exc).__name__}); this is a bug, please report it", instance=request.url.path
        )
