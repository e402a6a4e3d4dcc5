"""One pure ASGI middleware for every request: request id, upload size limit counted while
streaming, JSON access log and HTTP metrics. (Pure ASGI, not BaseHTTPMiddleware, so streaming
bodies and context variables pass through untouched.)"""

from __future__ import annotations

import json
import logging
import re
import time
import uuid

from service.core import logs
from service.core.metrics import Metrics

log = logging.getLogger("deepsim.access")
_RID = re.compile(r"^[A-Za-z0-9._-]{1,64}$")


class BodyTooLarge(Exception):
    pass


class RequestMiddleware:
    def __init__(self, app, max_body: int, metrics: Metrics):
        self.app, self.max_body, self.metrics = app, max_body, metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        rid = headers.get("x-request-id", "")
        rid = rid if _RID.match(rid) else uuid.uuid4().hex
        token = logs.request_id.set(rid)
        t0 = time.perf_counter()
        state = {"status": 500, "too_large": False, "started": False}
        limit = self.max_body

        async def send_413():
            body = json.dumps(
                {
                    "type": "tag:deepsim,2026:problem:content-too-large",
                    "title": "Content too large",
                    "status": 413,
                    "detail": f"request body over the limit of {limit} bytes (DEEPSIM_MAX_UPLOAD_BYTES)",
                    "field": "body",
                }
            ).encode()
            state["status"] = 413
            await send(
                {
                    "type": "http.response.start",
                    "status": 413,
                    "headers": [
                        (b"content-type", b"application/problem+json"),
                        (b"content-length", str(len(body)).encode()),
                        (b"x-request-id", rid.encode()),
                        (b"connection", b"close"),
                    ],
                }
            )
            await send({"type": "http.response.body", "body": body})

        try:
            declared = headers.get("content-length")
            if declared is not None and declared.isdigit() and int(declared) > limit:
                await send_413()
                return
            received = 0

            async def counting_receive():
                nonlocal received
                message = await receive()
                if message["type"] == "http.request":
                    received += len(message.get("body", b""))
                    if received > limit:
                        state["too_large"] = True
                        raise BodyTooLarge()
                return message

            async def tracking_send(message):
                if message["type"] == "http.response.start":
                    if state["too_large"]:
                        state["started"] = True
                        await send_413()
                        return
                    state["status"] = message["status"]
                    message.setdefault("headers", [])
                    message["headers"] = list(message["headers"]) + [(b"x-request-id", rid.encode())]
                elif state["too_large"]:
                    return
                await send(message)

            try:
                await self.app(scope, counting_receive, tracking_send)
            except BodyTooLarge:
                if not state["started"]:
                    await send_413()
        finally:
            dt = time.perf_counter() - t0
            route = scope.get("route")
            path_t = getattr(route, "path", None) or "unmatched"
            self.metrics.requests.labels(scope["method"], path_t, str(state["status"])).inc()
            self.metrics.latency.labels(scope["method"], path_t).observe(dt)
            if path_t not in ("/healthz", "/readyz", "/metrics"):
                extra = {
                    "method": scope["method"],
                    "path": scope["path"],
                    "status": state["status"],
                    "duration_ms": round(1000 * dt, 1),
                }
                jid = (scope.get("path_params") or {}).get("job_id")
                if jid:
                    extra["job_id"] = jid
                log.info("request", extra=extra)
            logs.request_id.reset(token)
