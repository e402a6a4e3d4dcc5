"""Crash safety: SIGKILL the server while a job runs; after a restart nothing is lost or stuck."""

import contextlib
import time
from pathlib import Path

import psutil
import pytest

from benchmarks.server_process import Server
from tests.helpers import corrupted_models, wait_for

SMALL = {"disp_min": "-12", "disp_max": "16"}
SLOW = {"disp_min": "-40", "disp_max": "48"}


def _post(c, pair, data):
    files = {n: (pair[n].name, pair[n].read_bytes()) for n in ("left", "right")}
    r = c.post("/v1/jobs", files=files, data=data)
    assert r.status_code == 202, r.text
    return r.json()["id"]


@contextlib.contextmanager
def serving(data, **settings):
    """A server on ``data`` for the block; stopped (if still alive) after it."""
    srv = Server(data, **settings).start()
    try:
        yield srv
    finally:
        srv.stop()


def _kill_while_running(srv: Server, jid: str) -> None:
    with srv.client() as c:
        wait_for(c, jid, statuses=("running",), timeout=60)
    workers = psutil.Process(srv.proc.pid).children(recursive=True)
    assert workers, "no worker process"
    srv.kill()
    gone, alive = psutil.wait_procs(workers, timeout=10)
    assert not alive, f"workers outlived the killed server: {alive}"


def test_sigkill_restart_recovers_jobs(tmp_path, small_pair, slow_pair):
    data = tmp_path / "data"
    with serving(data) as a, a.client() as c:
        done = _post(c, small_pair, SMALL)
        assert wait_for(c, done)["status"] == "successful"
        before = c.get(f"/v1/jobs/{done}/results/bundle.zip").content
        slow = _post(c, slow_pair, SLOW)
        queued = _post(c, small_pair, SMALL)
        _kill_while_running(a, slow)

    with serving(data) as b, b.client() as c:
        body = c.get(f"/v1/jobs/{slow}").json()
        assert body["status"] in ("accepted", "running"), body  # queued again, not stuck
        assert "restart" in (body["error"] or "")
        _kill_while_running(b, slow)  # interrupted a second time

    with serving(data) as c_srv:
        with c_srv.client() as c:
            body = wait_for(c, slow, timeout=120)
            assert body["status"] == "failed" and "interrupted 2 time(s)" in body["error"], body
            assert wait_for(c, queued, timeout=120)["status"] == "successful"
            assert c.get(f"/v1/jobs/{done}").json()["status"] == "successful"
            assert c.get(f"/v1/jobs/{done}/results/bundle.zip").content == before
            assert c.get("/v1/jobs").json()["total"] == 3
            assert all(j["status"] != "running" for j in c.get("/v1/jobs").json()["jobs"])


def test_restart_reruns_an_interrupted_job_to_success(tmp_path, small_pair, slow_pair):
    data = tmp_path / "data"
    with serving(data) as a, a.client() as c:
        slow = _post(c, slow_pair, SLOW)
        _kill_while_running(a, slow)
    with serving(data) as b, b.client() as c:
        body = wait_for(c, slow, timeout=180)
        assert body["status"] == "successful" and body["attempts"] == 2, body
        assert c.get(f"/v1/jobs/{slow}/results/disparity.tif").status_code == 200
        assert not list((data / "jobs" / slow / "results").glob(".*.part"))


def test_sigterm_stops_cleanly(tmp_path, small_pair):
    srv = Server(tmp_path / "data").start()
    workers = psutil.Process(srv.proc.pid).children(recursive=True)
    t0 = time.monotonic()
    srv.stop()
    # uvicorn re-raises SIGTERM after its graceful shutdown: -15 is a clean stop too
    assert srv.proc.returncode in (0, -15), srv.log.read_text()[-2000:]
    assert "Application shutdown complete" in srv.log.read_text()
    assert time.monotonic() - t0 < 20
    _, alive = psutil.wait_procs(workers, timeout=10)  # workers and multiprocessing's resource tracker
    assert not alive, alive


def test_sigterm_drains_a_running_job(tmp_path, slow_pair):
    """SIGTERM (docker stop) lets a running match finish within the grace period. The grace is
    far above the match's time on any machine (no deadline is the subject): the server exits when
    the match has finished, which is the event the test waits on."""
    srv = Server(tmp_path / "data", shutdown_grace_s=1800).start()
    with srv.client() as c:
        jid = _post(c, slow_pair, {"disp_min": "-24", "disp_max": "32"})
        wait_for(c, jid, statuses=("running",), timeout=600)
    srv.stop(wait_s=1900)  # SIGTERM, then waits past the grace period (not SIGKILL before it ends)
    assert srv.proc.returncode in (0, -15)
    srv2 = Server(tmp_path / "data").start()
    try:
        with srv2.client() as c:
            body = c.get(f"/v1/jobs/{jid}").json()
        assert body["status"] == "successful" and body["attempts"] == 1, body
    finally:
        srv2.stop()


def test_readiness_false_while_no_worker(tmp_path):
    srv = Server(tmp_path / "data").start()
    try:
        worker = next(
            p for p in psutil.Process(srv.proc.pid).children() if "resource_tracker" not in " ".join(p.cmdline())
        )
        worker.kill()
        seen = set()
        deadline = time.monotonic() + 30
        with srv.client() as c:
            while time.monotonic() < deadline:
                r = c.get("/readyz")
                seen.add(r.status_code)
                if 503 in seen and r.status_code == 200:
                    break
                if r.status_code == 503:
                    assert r.json()["ready"] is False and r.json()["reason"] and r.headers["retry-after"]
                time.sleep(0.01)
        assert seen == {200, 503}, seen  # not ready while the worker is replaced, ready again after
    finally:
        srv.stop()


def test_corrupt_model_refused_at_start(tmp_path):
    models = corrupted_models(Path(__file__).resolve().parents[2] / "models", tmp_path / "models", "msaff.onnx")
    srv = Server(tmp_path / "data", models_dir=models)
    with pytest.raises(RuntimeError, match="does not match the SHA-256"):
        srv.start(ready_timeout=30)
    assert srv.proc.returncode == 2
