"""Hostile and bad input: every error is a 4xx problem+json naming the field, never a 5xx or a hang."""

import io
import struct
import zlib

import httpx
import imagecodecs
import numpy as np
import pytest
import tifffile

from benchmarks.server_process import Server
from tests.helpers import wait_for

FORM = {"disp_min": "-12", "disp_max": "16"}
KEY = "s3cret-key"


def _png_claiming(width: int, height: int) -> bytes:
    """A PNG whose header claims width x height, with almost no data: a decompression bomb."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"\x00" * 1000))
        + chunk(b"IEND", b"")
    )


@pytest.fixture(scope="module")
def blobs(small_pair):
    left = small_pair["left"].read_bytes()
    img = np.zeros((50, 70), np.uint8)
    buf = io.BytesIO()
    tifffile.imwrite(buf, np.random.default_rng(0).integers(0, 255, (96, 96), dtype=np.uint8), compression="zlib")
    good_tif = buf.getvalue()
    return {
        "left": left,
        "right": small_pair["right"].read_bytes(),
        "truncated_png": left[: len(left) // 2],
        "garbage_tif": b"II*\x00" + bytes(range(256)) * 4,
        "truncated_tif": good_tif[: len(good_tif) // 3],
        "bomb_png": _png_claiming(100_000, 100_000),
        "small_png": imagecodecs.png_encode(img),
        "text": b"hello, this is not an image\n" * 10,
    }


@pytest.fixture(scope="module")
def strict(tmp_path_factory):
    root = tmp_path_factory.mktemp("strict")
    srv = Server(
        root / "data", api_key=KEY, max_upload_bytes=300_000, sync_max_pixels=20_000, body_idle_timeout_s=1
    ).start()
    yield srv
    srv.stop()


def problem(r: httpx.Response, status: int, field: str | None = None, fragment: str | None = None) -> dict:
    assert r.status_code == status, (r.status_code, r.text)
    assert r.headers["content-type"].startswith("application/problem+json"), r.headers
    body = r.json()
    assert body["status"] == status and body["title"] and body["detail"] and body["type"]
    if field is not None:
        assert body.get("field") == field, body
    if fragment is not None:
        assert fragment in body["detail"], body
    return body


def post_match(server, files, data=FORM, **kw):
    with server.client(timeout=60) as c:
        return c.post("/v1/match", files={k: (k + ".bin", v) for k, v in files.items()}, data=data, **kw)


def test_missing_file(server, blobs):
    problem(post_match(server, {"left": blobs["left"]}), 422, "right", "required")


def test_missing_file_job(server):
    problem(server.client().post("/v1/jobs", data=FORM), 422, "left", "missing")


def test_empty_file(server, blobs):
    problem(post_match(server, {"left": blobs["left"], "right": b""}), 422, "right", "empty")


def test_not_an_image(server, blobs):
    problem(post_match(server, {"left": blobs["text"], "right": blobs["right"]}), 422, "left", "not a TIFF, PNG, JPEG")


def test_truncated_png(server, blobs):
    problem(post_match(server, {"left": blobs["truncated_png"], "right": blobs["right"]}), 422, "left", "left:")


def test_truncated_png_job_fails_with_reason(server, blobs):
    with server.client() as c:
        r = c.post(
            "/v1/jobs", files={"left": ("l.png", blobs["truncated_png"]), "right": ("r.png", blobs["right"])}, data=FORM
        )
        assert r.status_code == 202
        body = wait_for(c, r.json()["id"])
    assert body["status"] == "failed" and body["error"].startswith("left:"), body
    assert str(server.data_dir) not in body["error"]


def test_corrupt_tiff(server, blobs):
    problem(post_match(server, {"left": blobs["garbage_tif"], "right": blobs["right"]}), 422, "left")


def test_truncated_tiff(server, blobs):
    r = post_match(server, {"left": blobs["truncated_tif"], "right": blobs["right"]})
    problem(r, 422, "left")


def test_decompression_bomb(server, blobs):
    problem(post_match(server, {"left": blobs["bomb_png"], "right": blobs["bomb_png"]}), 413, "left", "/v1/jobs")
    with server.client() as c:
        r = c.post(
            "/v1/jobs", files={"left": ("l.png", blobs["bomb_png"]), "right": ("r.png", blobs["bomb_png"])}, data=FORM
        )
    problem(r, 413, "left", "10000.0 MP")


def test_sizes_differ(server, blobs):
    problem(post_match(server, {"left": blobs["left"], "right": blobs["small_png"]}), 422, "right", "70x50")


def test_mask_wrong_size(server, blobs):
    files = {"left": blobs["left"], "right": blobs["right"], "left_mask": blobs["small_png"]}
    problem(post_match(server, files), 422, "left_mask", "70x50")


@pytest.mark.parametrize(
    "data, field, fragment",
    [
        ({"disp_min": "10", "disp_max": "-10"}, "disp_min", "greater than"),
        ({"disp_min": "-5", "disp_max": "100000"}, "disp_max", "width"),
        ({"disp_min": "-5"}, "disp_max", "both"),
        ({"disp_min": "abc", "disp_max": "3"}, "disp_min", "integer"),
        ({**FORM, "model": "nope"}, "model", "unknown model"),
        ({**FORM, "similarity": "l2"}, "similarity", "unknown similarity"),
        ({**FORM, "format": "tar"}, "format", None),
        ({**FORM, "model": "msaff", "precision": "int4"}, "precision", "unknown precision"),
        ({**FORM, "precision": "fp16"}, "precision", "unknown precision"),
        ({**FORM, "p1": "-1"}, "p1", "must be greater than 0"),
        ({**FORM, "p1": "inf"}, "p1", "is not a finite number"),
        ({**FORM, "p2": "nan"}, "p2", "is not a finite number"),
        ({**FORM, "p2_mode": "steep"}, "p2_mode", "choose one of adaptive, constant"),
        ({**FORM, "learned_levels": "0,x"}, "learned_levels", "level numbers"),
        ({**FORM, "levels": "0"}, "levels", "at least 1"),
        # passed over in silence before 2026-12-25 (200 with the default range, or NCC everywhere)
        ({**FORM, "dispmin": "0"}, "dispmin", "unknown field 'dispmin'"),
        ({**FORM, "disp_maxx": "5"}, "disp_maxx", "unknown field"),
        ({**FORM, "disp_min": ["-12", "-4"]}, "disp_min", "given 2 times"),
        ({**FORM, "model": "ncc", "precision": "int8"}, "precision", "model ncc runs no feature graph"),
        ({**FORM, "model": "msaff", "similarity": "cosine", "learned_levels": "0,9"}, "learned_levels", "level 9"),
    ],
)
def test_bad_parameters(server, blobs, data, field, fragment):
    problem(post_match(server, {"left": blobs["left"], "right": blobs["right"]}, data), 422, field, fragment)


def test_a_job_with_an_infinite_penalty_is_refused_and_never_created(server, blobs):
    """Before 2026-12-25 ``p2=inf`` created and ran the job, then answered 500 while writing its
    202 (Infinity is not JSON): the client never learnt the job's id."""
    with server.client() as c:
        before = c.get("/v1/jobs").json()["total"]
        files = {"left": ("l.png", blobs["left"]), "right": ("r.png", blobs["right"])}
        for field in ("p1", "p2"):
            r = c.post(
                "/v1/jobs", files=files, data={**FORM, field: "inf"}, headers={"Idempotency-Key": f"inf-{field}"}
            )
            problem(r, 422, field, "is not a finite number")
        assert c.get("/v1/jobs").json()["total"] == before


def test_not_multipart(server):
    with server.client() as c:
        r = c.post("/v1/match", json={"left": "x"})
    assert r.status_code in (400, 422)
    problem(r, r.status_code)


def test_wrong_query_type(server):
    problem(server.client().get("/v1/jobs?limit=abc"), 422, "limit")
    problem(server.client().get("/v1/jobs?status=done"), 422, "status")


def test_oversized_upload_declared(strict, blobs):
    big = b"\x89PNG" + b"\x00" * 400_000
    r = httpx.post(
        strict.url + "/v1/match",
        files={"left": ("l.png", big), "right": ("r.png", big)},
        data=FORM,
        headers={"X-API-Key": KEY},
        timeout=30,
    )
    problem(r, 413, "body", "limit")


def test_oversized_upload_streamed(strict):
    """No Content-Length (chunked): the limit is counted while the body streams in."""
    sent = {"bytes": 0}

    def body():
        boundary = b'--xyz\r\nContent-Disposition: form-data; name="left"; filename="l.png"\r\n\r\n'
        yield boundary
        for _ in range(100):  # 6.4 MB, far over the 300 kB limit
            sent["bytes"] += 65536
            yield b"\x00" * 65536

    try:
        r = httpx.post(
            strict.url + "/v1/match",
            content=body(),
            timeout=30,
            headers={"X-API-Key": KEY, "Content-Type": "multipart/form-data; boundary=xyz"},
        )
    except (httpx.RemoteProtocolError, httpx.WriteError):
        pytest.fail("the server dropped the connection instead of answering 413")
    problem(r, 413, "body")


def test_a_stalled_body_is_answered_408_and_closed(strict):
    """A client that declares 100 000 bytes and sends 6 was held 25 s and more with no answer
    before 2026-12-25; now the body's silence (DEEPSIM_BODY_IDLE_TIMEOUT_S, 1 s here) ends it
    with 408 problem+json and a closed connection."""
    import socket

    head = (
        "POST /v1/match HTTP/1.1\r\nHost: test\r\n"
        f"X-API-Key: {KEY}\r\nContent-Type: multipart/form-data; boundary=b\r\n"
        "Content-Length: 100000\r\n\r\n"
    )
    with socket.create_connection(("127.0.0.1", strict.port), timeout=60) as sock:
        sock.sendall(head.encode() + b"--b\r\n")
        answer = b""
        while chunk := sock.recv(65536):  # the server closes: recv ends with b""
            answer += chunk
    status, _, rest = answer.partition(b"\r\n")
    assert status.startswith(b"HTTP/1.1 408"), answer[:300]
    assert b"application/problem+json" in rest and b"DEEPSIM_BODY_IDLE_TIMEOUT_S" in rest


def test_sync_pixel_limit_points_to_jobs(strict):
    img = imagecodecs.png_encode(np.zeros((150, 150), np.uint8))
    r = httpx.post(
        strict.url + "/v1/match",
        files={"left": ("l.png", img), "right": ("r.png", img)},
        data=FORM,
        headers={"X-API-Key": KEY},
        timeout=30,
    )
    problem(r, 413, "left", "/v1/jobs")


def test_api_key(strict, blobs):
    assert httpx.get(strict.url + "/healthz").status_code == 200
    assert httpx.get(strict.url + "/readyz").status_code == 200
    for path in ("/v1/models", "/v1/jobs", "/metrics", "/openapi.json", "/docs"):
        problem(httpx.get(strict.url + path), 401, "X-API-Key")
        problem(httpx.get(strict.url + path, headers={"X-API-Key": "wrong"}), 401)
        assert httpx.get(strict.url + path, headers={"X-API-Key": KEY}).status_code == 200
    r = httpx.post(
        strict.url + "/v1/match", files={"left": ("l", blobs["left"]), "right": ("r", blobs["right"])}, data=FORM
    )
    problem(r, 401)


@pytest.mark.parametrize("given", ["../outside.png", "/etc/hostname", "sub/../../outside.png", "link.png"])
def test_path_outside_root(server, given):
    outside = server.input_root.parent / "outside.png"
    outside.write_bytes(b"x")
    link = server.input_root / "link.png"
    if not link.exists():
        link.symlink_to(outside)
    with server.client() as c:
        r = c.post("/v1/jobs", data={**FORM, "left_path": given, "right_path": given})
    problem(r, 422, "left_path", "outside the data root")


def test_path_missing(server):
    with server.client() as c:
        r = c.post("/v1/jobs", data={**FORM, "left_path": "nope.png", "right_path": "nope.png"})
    problem(r, 422, "left_path", "does not exist")


def test_unknown_job(server):
    with server.client() as c:
        problem(c.get("/v1/jobs/0123"), 404, "job_id")
        problem(c.delete("/v1/jobs/0123"), 404, "job_id")
        problem(c.get("/v1/jobs/0123/results/disparity.tif"), 404, "job_id")
        problem(c.get("/v1/nothing"), 404)
        problem(c.put("/v1/jobs"), 405)


def test_results_before_success(server, slow_pair, blobs):
    with server.client() as c:
        r = c.post(
            "/v1/jobs",
            files={
                "left": ("l.tif", slow_pair["left"].read_bytes()),
                "right": ("r.tif", slow_pair["right"].read_bytes()),
            },
            data={"disp_min": "-40", "disp_max": "48"},
        )
        jid = r.json()["id"]
        body = problem(c.get(f"/v1/jobs/{jid}/results/disparity.tif"), 409, None, "successful")
        assert body["job_status"] in ("accepted", "running")
        problem(c.get(f"/v1/jobs/{jid}/results/passwd"), 404, "name")
        c.delete(f"/v1/jobs/{jid}")


def test_a_model_damaged_after_start_is_the_servers_fault(tmp_path, blobs):
    """A graph that no longer matches its card is a fault of the installation: 500 problem+json
    without Retry-After, never the client's 422 (before 2026-12-25: 422 on the model field)."""
    import shutil

    from service.inference import registry

    models = tmp_path / "models"
    shutil.copytree(registry.models_dir(), models, ignore=shutil.ignore_patterns("__pycache__", "*.py"))
    srv = Server(tmp_path / "data", models_dir=models).start()
    try:
        graph = models / "msaff.onnx"
        graph.write_bytes(graph.read_bytes()[:-1] + b"\0")
        form = {**FORM, "model": "msaff", "similarity": "cosine"}
        r = post_match(srv, {"left": blobs["left"], "right": blobs["right"]}, form)
        body = problem(r, 500)
        assert "retry-after" not in r.headers and str(models) not in r.text and body.get("field") is None
    finally:
        srv.stop()


def test_a_refusal_answers_its_code_status_and_field_from_the_plan_table(server, blobs):
    """Each step's refusal is the problem's type slug: the schema's (range-order), the plan's
    (range-too-wide), the headers' (size-mismatch) in the API, and the data step's in the
    worker (no-valid-pixel: the code crosses the worker boundary typed)."""
    from service.core.refusals import REFUSALS

    zero = imagecodecs.png_encode(np.zeros((96, 96), np.uint8))
    cases = [
        (
            {"left": blobs["left"], "right": blobs["right"]},
            {"disp_min": "5", "disp_max": "-5"},
            "range-order",
            "disp_min",
        ),
        (
            {"left": blobs["left"], "right": blobs["right"]},
            {"disp_min": "-90", "disp_max": "90"},
            "range-too-wide",
            "disp_max",
        ),
        ({"left": blobs["left"], "right": blobs["small_png"]}, FORM, "size-mismatch", "right"),
        ({"left": blobs["left"], "right": blobs["right"], "left_mask": zero}, FORM, "no-valid-pixel", "left"),
    ]
    for files, data, code, field in cases:
        body = problem(post_match(server, files, data), REFUSALS[code].status, field)
        assert body["type"].endswith(f":problem:{code}"), body


def test_a_job_says_which_fields_change_nothing(server, blobs):
    """``similarity`` with model ncc runs nothing: the job is made, and says it ignored it."""
    with server.client() as c:
        files = {"left": ("l.png", blobs["left"]), "right": ("r.png", blobs["right"])}
        r = c.post("/v1/jobs", files=files, data={**FORM, "model": "ncc", "similarity": "mlp"})
        assert r.status_code == 202, r.text
        job = r.json()
        assert job["ignored"] == {"similarity": "model ncc runs no learned similarity"}
        assert job["parameters"]["model"] == "ncc" and job["parameters"]["similarity"] is None
        c.delete(f"/v1/jobs/{job['id']}")
