"""Helpers shared by test modules (fixtures live in conftest.py)."""

import time
from pathlib import Path


def wait_for(c, jid, statuses=("successful", "failed", "dismissed"), timeout=120.0, seen=None):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        body = c.get(f"/v1/jobs/{jid}").json()
        if seen is not None:
            seen.append((body["status"], body["progress"], body["stage"]))
        if body["status"] in statuses:
            return body
        time.sleep(0.05)
    raise AssertionError(f"job {jid} still {body['status']} after {timeout} s")


def until(predicate, timeout: float = 60.0, what: str = "the condition"):
    """Poll ``predicate`` until it returns something true (returned); AssertionError after
    ``timeout`` s. A test waits on a state this way, never on a fixed sleep."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = predicate()
        if got:
            return got
        time.sleep(0.05)
    raise AssertionError(f"{what} did not happen within {timeout} s")


def corrupted_models(source: Path, dest: Path, filename: str) -> Path:
    """A copy of the models folder ``source`` in ``dest`` with one byte of ``filename`` flipped."""
    import shutil

    shutil.copytree(source, dest)
    data = bytearray((dest / filename).read_bytes())
    data[len(data) // 2] ^= 0xFF
    (dest / filename).write_bytes(bytes(data))
    return dest
