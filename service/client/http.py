"""HTTP calls to a DeepSim service, retried with exponential backoff and jitter (stamina) on
connection errors, 429 and 5xx, waiting what ``Retry-After`` asks when the server says."""

from __future__ import annotations

import datetime as _dt
import email.utils
from collections.abc import Callable

import httpx
import stamina
from stamina.instrumentation import set_on_retry_hooks

set_on_retry_hooks([])  # retries are counted and reported by the batch client, not logged one by one

MAX_RETRY_AFTER_S = 120.0


class RetryableStatus(Exception):
    def __init__(self, response: httpx.Response):
        super().__init__(f"HTTP {response.status_code} from {response.request.url}")
        self.response = response
        self.retry_after = retry_after(response)


def retry_after(response: httpx.Response) -> float | None:
    """Seconds from a Retry-After header (delta-seconds or HTTP date), capped; None if absent."""
    value = response.headers.get("retry-after")
    if not value:
        return None
    try:
        return min(MAX_RETRY_AFTER_S, max(0.0, float(value)))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
        return min(MAX_RETRY_AFTER_S, max(0.0, (when - _dt.datetime.now(_dt.UTC)).total_seconds()))
    except (TypeError, ValueError):
        return None


def _backoff(exc: BaseException) -> bool | float:
    if isinstance(exc, httpx.TransportError):
        return True
    if isinstance(exc, RetryableStatus):
        return exc.retry_after if exc.retry_after is not None else True
    return False


class ServiceClient:
    """A thread-safe client; every call retries for at most ``retry_timeout`` seconds."""

    def __init__(
        self,
        url: str,
        api_key: str | None = None,
        timeout: float = 300.0,
        attempts: int = 30,
        retry_timeout: float = 900.0,
    ):
        headers = {"X-API-Key": api_key} if api_key else {}
        self.http = httpx.Client(
            base_url=url.rstrip("/"), headers=headers, timeout=httpx.Timeout(timeout, connect=10.0)
        )
        self.attempts, self.retry_timeout = attempts, retry_timeout
        self.retries = 0

    def close(self) -> None:
        self.http.close()

    def request(self, method: str, path: str, files: Callable[[], dict] | None = None, **kw) -> httpx.Response:
        """One call; ``files`` is a factory so that each retry sends the uploads from the start."""
        first = True
        for attempt in stamina.retry_context(
            on=_backoff,
            attempts=self.attempts,
            timeout=self.retry_timeout,
            wait_initial=0.5,
            wait_max=30.0,
            wait_jitter=1.0,
        ):
            with attempt:
                if not first:
                    self.retries += 1
                first = False
                opened = files() if files else None
                try:
                    r = self.http.request(method, path, files=opened, **kw)
                finally:
                    for value in (opened or {}).values():
                        value[1].close()
                if r.status_code == 429 or r.status_code >= 500:
                    raise RetryableStatus(r)
                return r
        raise AssertionError("unreachable")  # pragma: no cover

    def stream_to(self, path: str, dest) -> httpx.Response:
        """GET ``path`` appended to the open binary file ``dest`` (Range from its position), retried."""
        for attempt in stamina.retry_context(
            on=_backoff, attempts=self.attempts, timeout=self.retry_timeout, wait_initial=0.5, wait_max=30.0
        ):
            with attempt:
                start = dest.tell()
                headers = {"Range": f"bytes={start}-"} if start else {}
                with self.http.stream("GET", path, headers=headers) as r:
                    if r.status_code == 429 or r.status_code >= 500:
                        r.read()
                        raise RetryableStatus(r)
                    if r.status_code == 200 and start:
                        dest.seek(0)
                        dest.truncate()
                    elif r.status_code not in (200, 206):
                        r.read()
                        return r
                    for chunk in r.iter_bytes(1 << 20):
                        dest.write(chunk)
                    return r
        raise AssertionError("unreachable")  # pragma: no cover
