"""Scale-out on Celery and a real Redis server on loopback: two workers, ten jobs, a worker
killed in the middle of a job, an API replica started afterwards."""

import io
import os
import zipfile

import psutil
import pytest

from benchmarks.server_process import CeleryCluster, RedisProcess
from tests.helpers import until, wait_for

FORM = {"disp_min": "-12", "disp_max": "16"}
VISIBILITY_S = 10


@pytest.fixture(scope="module")
def redis_url(tmp_path_factory):
    """The Redis that .ci/run started (DEEPSIM_TEST_REDIS_URL), else a private one."""
    import redis

    given = os.environ.get("DEEPSIM_TEST_REDIS_URL")
    if given:
        redis.Redis.from_url(given).flushdb()
        yield given
        return
    try:
        proc = RedisProcess(tmp_path_factory.mktemp("redis"))
    except RuntimeError as exc:
        pytest.fail(f"{exc}; .ci/run installs it")
    yield proc.url
    proc.stop()


@pytest.fixture(scope="module")
def cluster(tmp_path_factory, redis_url):
    c = CeleryCluster(
        tmp_path_factory.mktemp("cluster"), redis_url, visibility_timeout_s=VISIBILITY_S, job_time_limit_s=120
    )
    c.start_worker("w1")
    c.start_worker("w2")
    try:
        c.start_api()
        c.wait_workers(2)
    except RuntimeError as exc:
        c.stop()
        pytest.fail(str(exc))
    yield c
    c.stop()


def _post(c, pair, data=FORM):
    files = {n: (pair[n].name, pair[n].read_bytes()) for n in ("left", "right")}
    r = c.post("/v1/jobs", files=files, data=data)
    assert r.status_code == 202, r.text
    return r.json()["id"]


def test_ten_jobs_on_two_workers(cluster, small_pair):
    api = cluster.apis[0]
    with api.client() as c:
        ids = [_post(c, small_pair) for _ in range(10)]
        for jid in ids:
            assert wait_for(c, jid, timeout=120)["status"] == "successful"
        disp = c.get(f"/v1/jobs/{ids[0]}/results/bundle.zip")
        assert "disparity.tif" in zipfile.ZipFile(io.BytesIO(disp.content)).namelist()
        metrics = c.get("/metrics").text
        assert 'deepsim_jobs{status="successful"}' in metrics
    done1, done2 = cluster.worker_jobs("w1"), cluster.worker_jobs("w2")
    assert set(ids) <= done1 | done2 and not (done1 & done2)
    assert done1 and done2, "both workers should take jobs"


def test_sync_match_and_cancel_through_celery(cluster, small_pair, slow_pair):
    api = cluster.apis[0]
    with api.client() as c:
        files = {n: (small_pair[n].name, small_pair[n].read_bytes()) for n in ("left", "right")}
        r = c.post("/v1/match", files=files, data=FORM)
        assert r.status_code == 200, r.text
        assert len(zipfile.ZipFile(io.BytesIO(r.content)).namelist()) == 5, "3 rasters, metadata, preview"
        bad = c.post("/v1/match", files={"left": ("l.png", files["left"][1][:300]), "right": files["right"]}, data=FORM)
        assert bad.status_code == 422 and bad.json()["field"] == "left"
        jid = _post(c, slow_pair, {"disp_min": "-40", "disp_max": "48"})
        wait_for(c, jid, statuses=("running",), timeout=60)
        assert c.delete(f"/v1/jobs/{jid}").json()["status"] == "dismissed"
        assert not (cluster.data / "jobs" / jid).exists()
        after = _post(c, small_pair)  # the workers still serve
        assert wait_for(c, after, timeout=60)["status"] == "successful"
        # a job run after it has finished: the cancelled one wrote nothing late
        assert c.get(f"/v1/jobs/{jid}").json()["status"] == "dismissed"


def test_killed_worker_loses_no_job_and_a_new_replica_sees_all(cluster, tmp_path):
    import tifffile

    from service.synthetic import random_dot_scene

    left, right = random_dot_scene(448, seed=9, depth=2.0).as_uint(8)
    pair = {"left": tmp_path / "l.tif", "right": tmp_path / "r.tif"}
    tifffile.imwrite(pair["left"], left)
    tifffile.imwrite(pair["right"], right)
    api = cluster.apis[0]
    with api.client() as c:
        jid = _post(c, pair, {"disp_min": "-24", "disp_max": "32"})
        wait_for(c, jid, statuses=("running",), timeout=60)
        runner = until(
            lambda: next((n for n in ("w1", "w2") if jid in cluster.worker_jobs(n, "match started")), None),
            what="a worker's log naming the job",
        )
        other = "w2" if runner == "w1" else "w1"
        cluster.kill_worker(runner)
        body = wait_for(c, jid, timeout=VISIBILITY_S + 120)
        assert body["status"] == "successful", body
        assert body["attempts"] == 2, body  # run again after the lost worker
    assert jid in cluster.worker_jobs(other)

    replica = cluster.start_api()  # started after everything above: sees the same jobs
    with api.client() as c1, replica.client() as c2:
        first, second = c1.get("/v1/jobs?limit=500").json(), c2.get("/v1/jobs?limit=500").json()
        assert first["total"] == second["total"] >= 13
        assert [(j["id"], j["status"]) for j in first["jobs"]] == [(j["id"], j["status"]) for j in second["jobs"]]
        assert c2.get(f"/v1/jobs/{jid}/results/disparity.tif").status_code == 200
    assert not [
        p for p in psutil.process_iter(["cmdline"]) if p.info["cmdline"] and f"{runner}@test" in p.info["cmdline"]
    ]
