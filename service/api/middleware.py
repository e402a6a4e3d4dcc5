"""One pure ASGI middleware for every request: request id, upload size limit counted while
streaming, a body that stops arriving answered 408, JSON access log and HTTP metrics. (Pure
ASGI, not BaseHTTPMiddleware, so streaming bodies and context variables pass through
untouched.)"""

from __future__ import annotations

import asyncio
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


class BodyStalled(Exception):
    pass


class RequestMiddleware:
    def __init__(self, app, max_body: int, metrics: Metrics, body_idle_timeout_s: float = 20.0):
        self.app, self.max_body, self.metrics = app, max_body, metrics
        self.body_idle_timeout_s = body_idle_timeout_s

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        rid = headers.get("x-request-id", "")
        rid = rid if _RID.match(rid) else uuid.uuid4().hex
        token = logs.request_id.set(rid)
        t0 = time.perf_counter()
        state = {"status": 500, "too_large": False, "stalled": False, "started": False, "body_done": False}
        limit, idle = self.max_body, self.body_idle_timeout_s

        async def send_413():
            await send_problem(
                413,
                "content-too-large",
                "Content too large",
                f"request body over the limit of {limit} bytes (DEEPSIM_MAX_UPLOAD_BYTES)",
            )

        async def send_408():
            await send_problem(
                408,
                "request-timeout",
                "Request timeout",
                f"the request body stopped arriving for {idle:g} s (DEEPSIM_BODY_IDLE_TIMEOUT_S)",
            )

        async def send_problem(status: int, slug: str, title: str, detail: str):
            body = json.dumps(
                {
                    "type": f"tag:deepsim,2026:problem:{slug}",
                    "title": title,
                    "status": status,
                    "detail": detail,
                    "field": "body",
                }
            ).encode()
            state["status"] = status
            await send(
                {
                    "type": "http.response.start",
                    "status": status,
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
                if state["body_done"]:  # after the body, a receive waits for the disconnect
                    return await receive()
                try:
                    message = await asyncio.wait_for(receive(), idle)
                except TimeoutError:
                    state["stalled"] = True
                    raise BodyStalled() from None
                if message["type"] == "http.request":
                    received += len(message.get("body", b""))
                    if received > limit:
                        state["too_large"] = True
                        raise BodyTooLarge()
                    state["body_done"] = not message.get("more_body", False)
                return message

            async def tracking_send(message):
                if message["type"] == "http.response.start":
                    if state["too_large"] or state["stalled"]:
                        state["started"] = True
                        await (send_413() if state["too_large"] else send_408())
                        return
                    state["status"] = message["status"]
                    message.setdefault("headers", [])
                    message["headers"] = list(message["headers"]) + [(b"x-request-id", rid.encode())]
                elif state["too_large"] or state["stalled"]:
                    return
                await send(message)

            try:
                await self.app(scope, counting_receive, tracking_send)
            except BodyTooLarge:
                if not state["started"]:
                    await send_413()
            except BodyStalled:
                if not state["started"]:
                    await send_408()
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
