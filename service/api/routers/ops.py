"""Prometheus metrics, the OpenAPI document and its offline reference page (behind the API key like
every non-health route)."""

from __future__ import annotations

import html

from fastapi import APIRouter, Depends, Request
from fastapi.responses import HTMLResponse, JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST

from service.api import deps
from service.jobs.backend import JobBackend

router = APIRouter()


@router.get("/metrics", tags=["ops"], summary="Prometheus metrics", response_class=Response)
def metrics(request: Request, backend: JobBackend = Depends(deps.backend)) -> Response:
    body = request.app.state.metrics.render(backend.stats(), backend.store.counts())
    return Response(body, media_type=CONTENT_TYPE_LATEST)


@router.get("/openapi.json", include_in_schema=False)
def openapi(request: Request) -> JSONResponse:
    return JSONResponse(request.app.openapi())


@router.get("/docs", include_in_schema=False)
def docs(request: Request) -> HTMLResponse:
    """The API reference as one self-contained page, built from the OpenAPI document: it needs no
    CDN, so it reads on a network that reaches nothing outside (Swagger UI loads from one). The
    document itself is ``/openapi.json``, for Swagger Editor, Redoc or Postman."""
    return HTMLResponse(reference_html(request.app.openapi()))


def _schema(spec: dict, node: dict) -> dict:
    """``node`` with its ``$ref`` (and a single ``allOf``) followed into the components."""
    while "$ref" in node or len(node.get("allOf", [])) == 1:
        node = node["allOf"][0] if "allOf" in node else node
        if "$ref" in node:
            name = node["$ref"].rsplit("/", 1)[-1]
            node = spec.get("components", {}).get("schemas", {}).get(name, {})
    return node


def _type(spec: dict, node: dict) -> str:
    node = _schema(spec, node)
    if "anyOf" in node:
        return " or ".join(_type(spec, n) for n in node["anyOf"] if n.get("type") != "null") or "any"
    if "enum" in node:
        return " | ".join(map(str, node["enum"]))
    return str(node.get("format") or node.get("type") or "object")


def reference_html(spec: dict) -> str:
    """Every route of the OpenAPI document ``spec``: method, path, summary, its parameters and
    form fields (type, required, description) and its answers, as plain escaped HTML."""
    e = html.escape
    out = [
        "<!doctype html><html lang=en><head><meta charset=utf-8><title>DeepSim API</title>",
        "<style>body{font:15px/1.45 system-ui,sans-serif;max-width:60rem;margin:2rem auto;padding:0 1rem}"
        "code{background:#f3f3f3;padding:0 .2em}table{border-collapse:collapse;margin:.4rem 0 1.2rem}"
        "td,th{border:1px solid #ccc;padding:.2rem .5rem;text-align:left;vertical-align:top}</style></head><body>",
        f"<h1>{e(spec.get('info', {}).get('title', 'API'))} {e(str(spec.get('info', {}).get('version', '')))}</h1>",
        "<p>Every route of <a href=/openapi.json><code>/openapi.json</code></a>. Errors are "
        "<code>application/problem+json</code> (RFC 9457) with <code>field</code> naming the faulty input.</p>",
    ]
    for path, methods in spec.get("paths", {}).items():
        for method, op in methods.items():
            out.append(f"<h2><code>{e(method.upper())} {e(path)}</code></h2><p>{e(op.get('summary', ''))}</p>")
            if op.get("description"):
                out.append(f"<p>{e(op['description'])}</p>")
            rows = [
                (
                    p["name"],
                    p.get("in", ""),
                    _type(spec, p.get("schema", {})),
                    p.get("required", False),
                    p.get("description") or _schema(spec, p.get("schema", {})).get("description", ""),
                )
                for p in op.get("parameters", [])
            ]
            for media, body in op.get("requestBody", {}).get("content", {}).items():
                form = _schema(spec, body.get("schema", {}))
                required = set(form.get("required", []))
                for name, prop in form.get("properties", {}).items():
                    rows.append((name, media, _type(spec, prop), name in required, prop.get("description", "")))
            if rows:
                out.append("<table><tr><th>field</th><th>in</th><th>type</th><th>required</th><th>what</th></tr>")
                out += [
                    f"<tr><td><code>{e(n)}</code></td><td>{e(w)}</td><td>{e(t)}</td><td>{'yes' if r else ''}</td>"
                    f"<td>{e(d)}</td></tr>"
                    for n, w, t, r, d in rows
                ]
                out.append("</table>")
            answers = ", ".join(
                f"{e(code)} {e(r.get('description', ''))}" for code, r in op.get("responses", {}).items()
            )
            out.append(f"<p>Answers: {answers}</p>")
    out.append("</body></html>")
    return "\n".join(out)
