"""Durable jobs through a real server: lifecycle, Range downloads, cancellation, idempotency, paging."""

import io
import json
import shutil
import uuid
import zipfile

import numpy as np
import tifffile

from tests.helpers import wait_for

FORM = {"disp_min": "-12", "disp_max": "16"}


def _files(pair, *names):
    return {n: (pair[n].name, pair[n].read_bytes()) for n in names}


def test_job_lifecycle_to_success(server, small_pair):
    with server.client() as c:
        r = c.post("/v1/jobs", files=_files(small_pair, "left", "right"), data=FORM)
        assert r.status_code == 202, r.text
        jid = r.json()["id"]
        assert r.headers["location"] == f"/v1/jobs/{jid}"
        assert r.json()["status"] in ("accepted", "running")
        seen = []
        body = wait_for(c, jid, seen=seen)
        assert body["status"] == "successful", body
        assert body["progress"] == 100 and body["started"] and body["finished"] and body["attempts"] == 1
        progress = [p for _, p, _ in seen]
        assert progress == sorted(progress)
        hrefs = {link["href"].rsplit("/", 1)[1] for link in body["links"] if link["rel"] == "results"}
        assert hrefs == {
            "disparity.tif",
            "similarity.tif",
            "occlusion.tif",
            "metadata.json",
            "preview.png",
            "bundle.zip",
        }
        disp = tifffile.imread(io.BytesIO(c.get(f"/v1/jobs/{jid}/results/disparity.tif").content))
        assert disp.shape == (96, 96) and disp.dtype == np.float32
        meta = c.get(f"/v1/jobs/{jid}/results/metadata.json").json()
        assert meta["disparity_range"] == {"min": -12, "max": 16}

        full = c.get(f"/v1/jobs/{jid}/results/bundle.zip")
        assert full.status_code == 200 and full.headers["accept-ranges"] == "bytes"
        half = len(full.content) // 2
        first = c.get(f"/v1/jobs/{jid}/results/bundle.zip", headers={"Range": f"bytes=0-{half - 1}"})
        rest = c.get(f"/v1/jobs/{jid}/results/bundle.zip", headers={"Range": f"bytes={half}-"})
        assert first.status_code == rest.status_code == 206
        assert first.content + rest.content == full.content
        # ranges that cannot be served are problem+json too (before 2026-12-25: an empty 416 and
        # a plain-text 400)
        url = f"/v1/jobs/{jid}/results/bundle.zip"
        past = c.get(url, headers={"Range": "bytes=999999999-"})
        assert past.status_code == 416 and past.headers["content-type"] == "application/problem+json"
        assert past.headers["content-range"] == f"bytes */{len(full.content)}" and past.json()["field"] == "Range"
        bad = c.get(url, headers={"Range": "bytes=5-2,abc"})
        assert bad.status_code == 400 and bad.headers["content-type"] == "application/problem+json"
        assert bad.json()["field"] == "Range" and "bad Range header" in bad.json()["detail"]
        zf = zipfile.ZipFile(io.BytesIO(full.content))
        np.testing.assert_array_equal(tifffile.imread(io.BytesIO(zf.read("disparity.tif"))), disp)
        png = c.get(f"/v1/jobs/{jid}/results/preview.png")
        assert png.headers["content-type"] == "image/png" and png.headers["content-disposition"].startswith("inline")
        assert png.content.startswith(b"\x89PNG") and zf.read("preview.png") == png.content


def test_job_from_paths_under_data_root(server, small_pair):
    for name in ("left", "right"):
        shutil.copy(small_pair[name], server.input_root / f"p-{name}.png")
    with server.client() as c:
        r = c.post("/v1/jobs", data={**FORM, "left_path": "p-left.png", "right_path": "p-right.png"})
        assert r.status_code == 202, r.text
        body = wait_for(c, r.json()["id"])
        assert body["status"] == "successful", body
        assert body["parameters"]["inputs"] == {"left": "p-left.png", "right": "p-right.png"}


def test_no_answer_and_no_result_names_a_server_path_or_host(server, small_pair):
    """A job's metadata, its record and an error show the inputs as the client named them (an
    upload's file name, a path as given), never the server's folders or its host name; before
    2026-12-25 metadata.json gave the job's absolute input paths and the host."""
    import platform

    shutil.copy(small_pair["right"], server.input_root / "q-right.png")
    host = platform.node()
    secrets = [str(server.data_dir.resolve()), str(server.input_root.resolve())] + ([host] if len(host) >= 6 else [])
    with server.client() as c:
        files = {"left": ("mine/l.png", small_pair["left"].read_bytes())}  # a client-side folder, dropped
        r = c.post("/v1/jobs", files=files, data={**FORM, "right_path": "q-right.png"})
        assert r.status_code == 202, r.text
        body = wait_for(c, r.json()["id"])
        assert body["status"] == "successful", body
        assert body["parameters"]["inputs"] == {"left": "upload:l.png", "right": "q-right.png"}
        text = c.get(f"/v1/jobs/{body['id']}/results/metadata.json").text
        meta = json.loads(text)
        assert {k: meta["inputs"][k] for k in ("left", "right", "left_mask")} == {
            "left": "upload:l.png",
            "right": "q-right.png",
            "left_mask": None,
        }
        assert "host" not in meta
        bad = c.post("/v1/jobs", files=files, data={**FORM, "right_path": "q-right.png", "model": "../../etc/passwd"})
        assert bad.status_code == 422 and "unknown model" in bad.text
        for answer in (text, r.text, json.dumps(body), bad.text):
            assert not [s for s in secrets if s in answer], answer


def test_cancel_running_job_removes_files(server, slow_pair, small_pair):
    with server.client() as c:
        r = c.post("/v1/jobs", files=_files(slow_pair, "left", "right"), data={"disp_min": "-40", "disp_max": "48"})
        jid = r.json()["id"]
        wait_for(c, jid, statuses=("running",))
        job_dir = server.data_dir / "jobs" / jid
        assert job_dir.is_dir()
        d = c.delete(f"/v1/jobs/{jid}")
        assert d.status_code == 200 and d.json()["status"] == "dismissed"
        assert not job_dir.exists()
        assert c.get(f"/v1/jobs/{jid}").json()["status"] == "dismissed"
        gone = c.get(f"/v1/jobs/{jid}/results/bundle.zip")  # 410 since 2026-12-25 (409 before)
        assert gone.status_code == 410 and gone.json()["job_status"] == "dismissed"
        # the killed worker is replaced: the next job runs
        r2 = c.post("/v1/jobs", files=_files(small_pair, "left", "right"), data=FORM)
        assert wait_for(c, r2.json()["id"])["status"] == "successful"
        # a job run after it has finished: the killed one wrote nothing late
        assert c.get(f"/v1/jobs/{jid}").json()["status"] == "dismissed"


def test_cancel_queued_job(server, slow_pair, small_pair):
    with server.client() as c:
        busy = c.post("/v1/jobs", files=_files(slow_pair, "left", "right"), data={"disp_min": "-40", "disp_max": "48"})
        queued = c.post("/v1/jobs", files=_files(small_pair, "left", "right"), data=FORM)
        qid = queued.json()["id"]
        assert c.get(f"/v1/jobs/{qid}").json()["status"] == "accepted"
        assert c.delete(f"/v1/jobs/{qid}").json()["status"] == "dismissed"
        c.delete(f"/v1/jobs/{busy.json()['id']}")
        # a job queued after it has run to its end: the pool passed the dismissed one over
        later = c.post("/v1/jobs", files=_files(small_pair, "left", "right"), data=FORM).json()["id"]
        assert wait_for(c, later)["status"] == "successful"
        body = c.get(f"/v1/jobs/{qid}").json()
        assert body["status"] == "dismissed" and body["started"] is None


def test_idempotent_retry_returns_the_same_job(server, small_pair):
    key = uuid.uuid4().hex
    with server.client() as c:
        before = c.get("/v1/jobs").json()["total"]
        first = c.post(
            "/v1/jobs", files=_files(small_pair, "left", "right"), data=FORM, headers={"Idempotency-Key": key}
        )
        again = c.post(
            "/v1/jobs", files=_files(small_pair, "left", "right"), data=FORM, headers={"Idempotency-Key": key}
        )
        assert first.status_code == 202 and again.status_code == 200
        assert again.headers["idempotent-replayed"] == "true"
        assert first.json()["id"] == again.json()["id"]
        assert again.headers["location"] == first.headers["location"]
        assert c.get("/v1/jobs").json()["total"] == before + 1
        other = c.post(
            "/v1/jobs",
            files=_files(small_pair, "left", "right"),
            data={**FORM, "disp_max": "20"},
            headers={"Idempotency-Key": key},
        )
        assert other.status_code == 409 and other.json()["field"] == "Idempotency-Key"
        assert c.get("/v1/jobs").json()["total"] == before + 1
        wait_for(c, first.json()["id"])


def test_paging(server, small_pair):
    with server.client() as c:
        ids = {c.post("/v1/jobs", files=_files(small_pair, "left", "right"), data=FORM).json()["id"] for _ in range(5)}
        total = c.get("/v1/jobs").json()["total"]
        seen, url = [], "/v1/jobs?limit=2"
        while url:
            page = c.get(url).json()
            assert page["total"] == total and len(page["jobs"]) <= 2
            seen += [j["id"] for j in page["jobs"]]
            url = next((link["href"] for link in page["links"] if link["rel"] == "next"), None)
        assert len(seen) == len(set(seen)) == total and ids <= set(seen)
        newest = c.get("/v1/jobs?limit=5").json()["jobs"]
        assert {j["id"] for j in newest} == ids  # newest first
        assert all(j["status"] in ("accepted", "running", "successful") for j in newest)
        filtered = c.get("/v1/jobs?status=dismissed&limit=500").json()
        assert all(j["status"] == "dismissed" for j in filtered["jobs"])
        for jid in ids:
            wait_for(c, jid)
        assert json.loads(c.get(f"/v1/jobs/{jid}/results/metadata.json").text)["inputs"]["size"]["width"] == 96


def test_a_job_carries_its_estimate_and_one_that_cannot_fit_is_refused(tmp_path, small_pair):
    """POST /v1/jobs answers the pre-flight estimate in its 202 body; a job whose estimate exceeds
    DEEPSIM_WORKER_MEMORY_MB is refused with 413 and the estimate, before it is queued."""
    from benchmarks.server_process import Server

    srv = Server(tmp_path / "data", worker_memory_mb=256).start()
    try:
        with srv.client() as c:
            ok = c.post("/v1/jobs", files=_files(small_pair, "left", "right"), data={**FORM, "model": "ncc"})
            assert ok.status_code == 202, ok.text
            est = ok.json()["estimate"]
            assert 0 < est["peak_memory_mb"] < 256 and est["levels"][-1]["shape"] == [96, 96]
            assert c.get(ok.headers["Location"]).json()["estimate"] == est
            big = c.post(
                "/v1/jobs",
                files=_files(small_pair, "left", "right"),
                data={**FORM, "model": "msaff", "similarity": "cosine"},
            )
            assert big.status_code == 413, big.text
            body = big.json()
            assert body["type"].endswith("too-much-memory") and body["estimate"]["peak_memory_mb"] > 256
            assert "DEEPSIM_WORKER_MEMORY_MB" in body["detail"]
            assert c.get("/v1/jobs").json()["total"] == 1  # the refused job was never recorded
            wait_for(c, ok.json()["id"])
    finally:
        srv.stop()
