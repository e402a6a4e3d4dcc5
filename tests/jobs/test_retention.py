"""Finished jobs are removed once past their retention (``DEEPSIM_RETENTION_HOURS``): files and
records; queued and running jobs never are."""

import datetime as dt
import time

from service.core.metrics import Metrics
from service.core.settings import Settings
from service.jobs.local import LocalBackend
from tests.helpers import wait_for


def test_a_sweep_removes_finished_jobs_past_their_age_and_nothing_else(tmp_path):
    backend = LocalBackend(Settings(data_dir=tmp_path / "data"), Metrics())
    try:
        store = backend.store
        ids = {}
        for status in ("successful", "failed", "dismissed", "running", "accepted"):
            job, _ = store.create({})
            backend.job_dir(job.id).mkdir(parents=True)
            (backend.job_dir(job.id) / "result.txt").write_text(status)
            if status != "accepted":
                store.mark_running(job.id)
            if status in ("successful", "failed"):
                store.finish(job.id, status)
            elif status == "dismissed":
                store.dismiss(job.id)
            ids[status] = job.id
        now = dt.datetime.now(dt.UTC)
        assert backend.sweep(3600, now) == []  # all ended under an hour ago
        gone = backend.sweep(3600, now + dt.timedelta(hours=2))
        assert sorted(gone) == sorted(ids[s] for s in ("successful", "failed", "dismissed"))
        for status, jid in ids.items():
            kept = status in ("running", "accepted")
            assert (store.get(jid) is not None) == kept and backend.job_dir(jid).is_dir() == kept, status
    finally:
        backend.store.close()


def test_the_service_sweeps_on_its_own(tmp_path, small_pair):
    """A real server with a retention of about a second: a finished job answers 404 soon after,
    its folder gone; the sweep is the lifespan's, not the test's."""
    from benchmarks.server_process import Server

    srv = Server(tmp_path / "data", retention_hours=0.0003, retention_sweep_s=0.2).start()
    try:
        with srv.client() as c:
            files = {n: (small_pair[n].name, small_pair[n].read_bytes()) for n in ("left", "right")}
            jid = c.post("/v1/jobs", files=files, data={"disp_min": "-12", "disp_max": "16"}).json()["id"]
            assert wait_for(c, jid)["status"] == "successful"
            ended = time.monotonic()
            while c.get(f"/v1/jobs/{jid}").status_code != 404:  # waits on the sweep (a second or two)
                assert time.monotonic() - ended < 120, "a finished job outlived its retention"
                time.sleep(0.05)
            assert not (srv.data_dir / "jobs" / jid).exists()
    finally:
        srv.stop()
