"""POST /v1/match through a real server: the bundle's contents equal the command line's."""

import io
import json
import time
import zipfile

import numpy as np
import tifffile

from service.cli import main
from service.inference import registry

FORM = {"disp_min": "-12", "disp_max": "16"}


def _files(pair, *names):
    return {n: (pair[n].name, pair[n].read_bytes()) for n in names}


def test_sync_match_bundle_equals_command_line(server, small_pair, tmp_path):
    with server.client() as c:
        r = c.post("/v1/match", files=_files(small_pair, "left", "right", "left_mask"), data=FORM)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/zip"
    zf = zipfile.ZipFile(io.BytesIO(r.content))
    assert sorted(zf.namelist()) == ["disparity.tif", "metadata.json", "occlusion.tif", "preview.png", "similarity.tif"]
    disp = tifffile.imread(io.BytesIO(zf.read("disparity.tif")))
    sim = tifffile.imread(io.BytesIO(zf.read("similarity.tif")))
    occ = tifffile.imread(io.BytesIO(zf.read("occlusion.tif")))
    meta = json.loads(zf.read("metadata.json"))
    assert disp.dtype == np.float32 and sim.dtype == np.float32 and occ.dtype == np.uint8
    assert disp.shape == sim.shape == occ.shape == (96, 96)
    assert meta["disparity_range"] == {"min": -12, "max": 16}
    assert set(np.unique(occ)) <= {0, 1}

    out = tmp_path / "cli"
    rc = main(
        [
            "match",
            str(small_pair["left"]),
            str(small_pair["right"]),
            "--out",
            str(out),
            "--quiet",
            "--disp-min",
            "-12",
            "--disp-max",
            "16",
            "--left-mask",
            str(small_pair["left_mask"]),
        ]
    )
    assert rc == 0
    np.testing.assert_array_equal(tifffile.imread(out / "disparity.tif"), disp)
    np.testing.assert_array_equal(tifffile.imread(out / "occlusion.tif"), occ)


def test_sync_match_npz(server, small_pair):
    with server.client() as c:
        r = c.post("/v1/match", files=_files(small_pair, "left", "right"), data={**FORM, "format": "npz"})
    assert r.status_code == 200, r.text
    z = np.load(io.BytesIO(r.content))
    assert z["disparity"].shape == (96, 96) and z["disparity"].dtype == np.float32
    assert z["occlusion"].dtype == np.uint8
    assert json.loads(str(z["metadata"]))["model"]["name"] == registry.default_model()  # no model asked


def test_sync_match_takes_the_sgm_overrides(server, small_pair):
    """The request schema's P1, P2 mode and levels reach the matcher over HTTP as on the command line."""
    form = {**FORM, "p1": "0.2", "p2_mode": "constant", "levels": "2"}
    with server.client() as c:
        r = c.post("/v1/match", files=_files(small_pair, "left", "right"), data=form)
    assert r.status_code == 200, r.text
    meta = json.loads(zipfile.ZipFile(io.BytesIO(r.content)).read("metadata.json"))
    assert len(meta["levels"]) == 2
    for level in meta["levels"]:
        assert level["penalties"]["p1"] == 0.2 and level["penalties"]["adaptive"] is False
    assert meta["parameters"]["p1"] == 0.2 and meta["parameters"]["p2_mode"] == "constant"


def test_sync_match_learned_model(server, small_pair):
    with server.client() as c:
        form = {**FORM, "model": "msaff", "similarity": "cosine"}
        r = c.post("/v1/match", files=_files(small_pair, "left", "right"), data=form)
    assert r.status_code == 200, r.text
    bundle = zipfile.ZipFile(io.BytesIO(r.content))
    meta = json.loads(bundle.read("metadata.json"))
    assert meta["model"]["name"] == "msaff" and len(meta["model"]["sha256"]["msaff.onnx"]) == 64
    assert meta["model"]["runs"]["networks"] == ["msaff.onnx (features)"]
    # the pair's known disparities are found (small_pair is random_dot_scene(96, seed=2))
    from service.synthetic import random_dot_scene

    s = random_dot_scene(96, seed=2)
    d = tifffile.imread(io.BytesIO(bundle.read("disparity.tif")))
    ok = ~s.occluded
    assert (np.abs(d - s.disparity)[ok] > 1).mean() < 0.03


def test_health_models_metrics(server, small_pair):
    with server.client() as c:
        assert c.get("/healthz").json()["status"] == "ok"
        ready = c.get("/readyz").json()
        assert ready["ready"] and ready["workers"]["ready"] == 1 and "msaff" in ready["models"]
        models = c.get("/v1/models").json()
        assert {m["name"] for m in models["models"]} >= {"ncc", "msaff", "fusion"} and models["default"] == "fusion"
        msaff = next(m for m in models["models"] if m["name"] == "msaff")
        assert set(msaff["similarities"]) == {"cosine", "mlp"} and len(msaff["sha256"]["msaff.onnx"]) == 64
        assert msaff["moved"] == {"fused": "fusion"} and not msaff["default"]
        fusion = next(m for m in models["models"] if m["name"] == "fusion")
        assert fusion["default"] and fusion["similarities"] == ["fused"] and list(fusion["sha256"]) == ["fusion.onnx"]
        assert fusion["runs"]["fused"]["networks"] == ["fusion.onnx (classifier, 3 member(s))"]
        c.post("/v1/match", files=_files(small_pair, "left", "right"), data=FORM).raise_for_status()
        text = c.get("/metrics").text
        assert 'deepsim_http_requests_total{method="POST",route="/v1/match",status="200"}' in text
        assert "deepsim_megapixels_total" in text and "deepsim_queue_depth" in text
        assert 'deepsim_stage_duration_seconds_count{stage="sgm"}' in text
        page = c.get("/docs")  # a reference that reads offline: nothing loads from elsewhere
        assert page.status_code == 200 and "<code>POST /v1/jobs</code>" in page.text and "disp_min" in page.text
        assert "src=" not in page.text and "https://" not in page.text and "http://" not in page.text
        assert "/v1/jobs" in c.get("/openapi.json").json()["paths"]
        r = c.get("/healthz", headers={"X-Request-ID": "abc-123"})
        assert r.headers["x-request-id"] == "abc-123"


def test_json_logs_carry_request_and_job_ids(server, small_pair):
    with server.client() as c:
        r = c.post(
            "/v1/jobs", files=_files(small_pair, "left", "right"), data=FORM, headers={"X-Request-ID": "logtest-1"}
        )
        jid = r.json()["id"]
        for _ in range(300):
            if c.get(f"/v1/jobs/{jid}").json()["status"] == "successful":
                break
            time.sleep(0.1)
    lines = [json.loads(line) for line in server.log.read_text().splitlines() if line.startswith("{")]
    assert any(rec.get("request_id") == "logtest-1" and rec.get("path") == "/v1/jobs" for rec in lines)
    assert any(
        rec.get("job_id") == jid and rec["logger"] == "deepsim.worker" and rec["message"] == "match done"
        for rec in lines
    )


def test_a_sync_client_that_goes_away_stops_its_match(server, slow_pair):
    """A client that gives up on /v1/match (here after 3 s of a match that takes much longer)
    frees its worker within 2 s: the match is stopped as a cancelled job's is, and counted as
    cancelled. Before 2026-12-25 the worker went on for minutes for nobody."""
    import httpx
    import pytest

    with server.client() as c:
        before = c.get("/metrics").text.count('outcome="cancelled"')
    files = _files(slow_pair, "left", "right")
    with server.client(timeout=httpx.Timeout(60.0, read=3.0)) as c:
        with pytest.raises(httpx.ReadTimeout):
            c.post("/v1/match", files=files, data={"disp_min": "-40", "disp_max": "48"})
    gone = time.monotonic()
    with server.client() as c:
        while c.get("/readyz").json()["workers"]["busy"]:
            assert time.monotonic() - gone < 30, "the worker is still busy for a client that left"
            time.sleep(0.05)
        freed = time.monotonic() - gone
        assert freed < 2.0, freed
        metrics = c.get("/metrics").text
        assert 'deepsim_tasks_total{kind="sync",outcome="cancelled"}' in metrics
        assert metrics.count('outcome="cancelled"') > before
        # the replaced worker serves the next request
        r = c.post("/v1/match", files=_files(slow_pair, "left", "right"), data={"disp_min": "-4", "disp_max": "4"})
        assert r.status_code == 200, r.text
