"""Load: 20 concurrent clients. Every request succeeds or gets 429 with Retry-After; no job is
lost or duplicated; the server's memory stays bounded."""

import concurrent.futures as cf
import io
import threading
import time
import uuid
import zipfile

import pytest

from benchmarks.server_process import Server
from tests.helpers import wait_for

CLIENTS = 20
FORM = {"disp_min": "-12", "disp_max": "16"}


@pytest.fixture(scope="module")
def loaded(tmp_path_factory):
    srv = Server(tmp_path_factory.mktemp("load") / "data", workers=2, queue_size=6).start()
    yield srv
    srv.stop()


class _Sampler(threading.Thread):
    def __init__(self, srv):
        super().__init__(daemon=True)
        self.srv, self.peak, self.stop_flag = srv, 0, threading.Event()

    def run(self):
        while not self.stop_flag.is_set():
            self.peak = max(self.peak, self.srv.rss_bytes())
            time.sleep(0.1)


def test_concurrent_sync_matches(loaded, small_pair):
    files = {n: (small_pair[n].name, small_pair[n].read_bytes()) for n in ("left", "right")}
    sampler = _Sampler(loaded)
    sampler.start()

    def client(_):
        out = []
        with loaded.client(timeout=120) as c:
            for _ in range(4):
                r = c.post("/v1/match", files=files, data=FORM)
                if r.status_code == 200:
                    assert sorted(zipfile.ZipFile(io.BytesIO(r.content)).namelist())[0] == "disparity.tif"
                elif r.status_code == 429:
                    assert int(r.headers["retry-after"]) >= 1
                    assert r.headers["content-type"].startswith("application/problem+json")
                out.append(r.status_code)
        return out

    with cf.ThreadPoolExecutor(CLIENTS) as ex:
        statuses = [s for batch in ex.map(client, range(CLIENTS)) for s in batch]
    sampler.stop_flag.set()
    sampler.join()
    assert len(statuses) == 4 * CLIENTS
    assert set(statuses) <= {200, 429}, statuses
    assert statuses.count(200) >= CLIENTS  # the workers kept serving
    print(f"\nsync: {statuses.count(200)} ok, {statuses.count(429)} x 429, peak RSS {sampler.peak / 2**20:.0f} MiB")
    # the API process and two workers, each holding every shipped graph's session (about 350 MiB
    # measured with this test's -s output) and, where the numba kernels run, numba with its
    # compiled kernels (``memory.NUMBA_MB`` each); a leak of the 80 uploads or their results
    # would show
    from service.pipeline.kernels import expected
    from service.pipeline.memory import NUMBA_MB

    kernels_mb = 2 * NUMBA_MB if expected() == "numba" else 0.0
    assert sampler.peak < (768 + kernels_mb) * 2**20


def test_concurrent_jobs_none_lost_or_duplicated(loaded, small_pair):
    files = {n: (small_pair[n].name, small_pair[n].read_bytes()) for n in ("left", "right")}
    with loaded.client() as c:
        before = c.get("/v1/jobs").json()["total"]

    def client(i):
        accepted = {}
        with loaded.client(timeout=120) as c:
            for j in range(3):
                key = f"load-{i}-{j}-{uuid.uuid4().hex[:6]}"
                # a client that retries, as the batch client does, for as long as a slow (busy)
                # machine takes to drain the queue, not for a fixed count of tries
                deadline = time.monotonic() + 300
                while True:
                    r = c.post("/v1/jobs", files=files, data=FORM, headers={"Idempotency-Key": key})
                    if r.status_code in (200, 202) or time.monotonic() > deadline:
                        break
                    assert r.status_code == 429, r.text
                    time.sleep(min(float(r.headers["retry-after"]), 0.5))
                assert r.status_code in (200, 202), "never admitted"
                again = c.post("/v1/jobs", files=files, data=FORM, headers={"Idempotency-Key": key})
                if again.status_code != 429:  # a retried POST (lost answer): the same job
                    assert again.status_code == 200 and again.json()["id"] == r.json()["id"]
                accepted[key] = r.json()["id"]
        return accepted

    with cf.ThreadPoolExecutor(CLIENTS) as ex:
        results = {}
        for part in ex.map(client, range(CLIENTS)):
            results.update(part)
    assert len(results) == 3 * CLIENTS and len(set(results.values())) == 3 * CLIENTS
    with loaded.client() as c:
        for jid in results.values():
            assert wait_for(c, jid, timeout=300)["status"] == "successful"
        listing = c.get("/v1/jobs?limit=500").json()
    assert listing["total"] == before + 3 * CLIENTS
    assert set(results.values()) <= {j["id"] for j in listing["jobs"]}
