"""The batch client against a real server: manifest checks, concurrency, sidecars, resume,
retries on 429, a failing row, a server killed and restarted mid-batch."""

import json
import signal
import subprocess
import sys
import time

import imagecodecs
import pytest

from benchmarks.server_process import Server
from service.cli import main
from service.client import manifest
from service.synthetic import random_dot_scene


def _write_pairs(d, n, size=96, seed0=0):
    rows = []
    for i in range(n):
        left, right = random_dot_scene(size, seed=seed0 + i).as_uint(8)
        imagecodecs.imwrite(str(d / f"l{i}.png"), left)
        imagecodecs.imwrite(str(d / f"r{i}.png"), right)
        rows.append({"id": f"pair-{i}", "left": f"l{i}.png", "right": f"r{i}.png", "disp_min": -12, "disp_max": 16})
    return rows


def _csv(path, rows, columns=("id", "left", "right", "disp_min", "disp_max", "model")):
    lines = [",".join(columns)] + [",".join(str(r.get(c, "")) for c in columns) for r in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def _jsonl(path, rows):
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


@pytest.fixture(scope="module")
def batch_server(tmp_path_factory):
    srv = Server(tmp_path_factory.mktemp("batch") / "data", workers=1, queue_size=1).start()
    yield srv
    srv.stop()


def _total(srv):
    with srv.client() as c:
        return c.get("/v1/jobs").json()["total"]


def _batch(args, capsys):
    rc = main(["batch", *map(str, args)])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_manifest_errors_are_all_reported_before_sending(tmp_path, capsys, batch_server):
    rows = _write_pairs(tmp_path, 2)
    bad = rows + [
        {"id": "pair-0", "left": "l0.png", "right": "r0.png"},
        {"id": "x y", "left": "nope.png", "right": "r0.png"},
        {"id": "inv", "left": "l0.png", "right": "r0.png", "disp_min": 5, "disp_max": -5},
        {"id": "half", "left": "l0.png", "right": "r0.png", "disp_min": 5},
        {"id": "txt", "left": "l0.png", "right": "r0.png", "disp_min": "a", "disp_max": 3},
        # before 2026-12-25 sent, answered 500, and retried every 30 s for ever
        {"id": "inf", "left": "l0.png", "right": "r0.png", "p2": "inf"},
    ]
    before = _total(batch_server)
    columns = ("id", "left", "right", "disp_min", "disp_max", "model", "p2")
    manifest_path = _csv(tmp_path / "m.csv", bad, columns)
    rc, _, err = _batch([manifest_path, "--url", batch_server.url, "--out", tmp_path / "o"], capsys)
    assert rc == 2
    for fragment in (
        "already used on line 2",
        "'x y'",
        "'nope.png' not found",
        "greater than",
        "both",
        "'a' is not",
        "p2 'inf' is not a finite number",
    ):
        assert fragment in err, err
    assert _total(batch_server) == before
    with pytest.raises(manifest.ManifestError, match="unknown column"):
        manifest.load(_jsonl(tmp_path / "m.jsonl", [{**rows[0], "colour": "red"}]))


def test_manifest_takes_every_field_of_the_request_schema(tmp_path):
    """Columns beyond the range and model are the request schema's, checked by it, sent as form
    fields; a bad one is reported with its line and field."""
    rows = _write_pairs(tmp_path, 2)
    extra = ("precision", "levels", "learned_levels", "p1", "p2", "p2_mode")
    rows[0].update(precision="int8", levels=3, learned_levels="0;1", p1=0.3, p2=1.5, p2_mode="constant")
    path = _csv(tmp_path / "m.csv", rows, ("id", "left", "right", "disp_min", "disp_max", "model", *extra))
    with pytest.raises(manifest.ManifestError) as info:
        manifest.load(path)
    assert "m.csv:2: learned_levels '0;1'" in str(info.value) and "level numbers" in str(info.value)
    rows[0]["learned_levels"] = 1
    loaded = manifest.load(
        _csv(tmp_path / "m.csv", rows, ("id", "left", "right", "disp_min", "disp_max", "model", *extra))
    )
    assert loaded[0].form() == {
        "disp_min": "-12",
        "disp_max": "16",
        "precision": "int8",
        "levels": "3",
        "learned_levels": "1",
        "p1": "0.3",
        "p2": "1.5",
        "p2_mode": "constant",
    }
    assert loaded[1].form() == {"disp_min": "-12", "disp_max": "16"}
    rows[1]["p2_mode"] = "steep"
    with pytest.raises(manifest.ManifestError, match=r"m.csv:3: unknown p2_mode 'steep'"):
        manifest.load(_csv(tmp_path / "m.csv", rows, ("id", "left", "right", "disp_min", "disp_max", *extra)))
    # a row that would have been retried for ever (the service answered 500) is refused up front
    rows[1]["p2_mode"], rows[1]["p2"] = "constant", "inf"
    with pytest.raises(manifest.ManifestError, match=r"m.csv:3: p2 'inf' is not a finite number"):
        manifest.load(_csv(tmp_path / "m.csv", rows, ("id", "left", "right", "disp_min", "disp_max", *extra)))


def test_batch_runs_resumes_and_forces(tmp_path, capsys, batch_server):
    rows = _write_pairs(tmp_path, 6)
    rows[1].update(model="msaff", similarity="cosine")
    m = _jsonl(tmp_path / "m.jsonl", rows)
    out = tmp_path / "out"
    before = _total(batch_server)
    rc, stdout, _ = _batch([m, "--url", batch_server.url, "--out", out, "--concurrency", "3", "--json"], capsys)
    assert rc == 0, stdout
    events = [json.loads(line) for line in stdout.splitlines()]
    summary = events[-1]
    assert summary["event"] == "summary" and summary["done"] == 6 and summary["failed"] == 0
    assert summary["retries"] > 0  # one worker, a queue of 1, 4 rows in flight: 429s, honoured
    for r in rows:
        d = out / r["id"]
        assert sorted(p.name for p in d.iterdir()) == [
            "disparity.tif",
            "job.json",
            "metadata.json",
            "occlusion.tif",
            "preview.png",
            "similarity.tif",
        ]
        side = json.loads((d / "job.json").read_text())
        assert side["job"] and side["row"] == r["id"]
    side = json.loads((out / "pair-1" / "job.json").read_text())
    assert side["model"]["name"] == "msaff" and len(side["model"]["sha256"]["msaff.onnx"]) == 64
    # the row's parameters as the schema types them: numbers, not the form's strings
    assert isinstance(side["parameters"]["disp_min"], int) and side["parameters"]["similarity"] == "cosine"
    assert _total(batch_server) == before + 6

    t0 = time.monotonic()
    rc, stdout, _ = _batch([m, "--url", batch_server.url, "--out", out, "--json"], capsys)
    summary = json.loads(stdout.splitlines()[-1])
    assert rc == 0 and summary["skipped"] == 6 and summary["done"] == 0
    assert time.monotonic() - t0 < 10
    assert _total(batch_server) == before + 6

    (out / "pair-3" / "disparity.tif").unlink()  # a lost output is redone, the others skipped
    rc, stdout, _ = _batch([m, "--url", batch_server.url, "--out", out, "--json"], capsys)
    summary = json.loads(stdout.splitlines()[-1])
    assert rc == 0 and summary["skipped"] == 5 and summary["done"] == 1
    assert _total(batch_server) == before + 7

    rc, stdout, _ = _batch([m, "--url", batch_server.url, "--out", out, "--json", "--force"], capsys)
    assert rc == 0 and json.loads(stdout.splitlines()[-1])["done"] == 6
    assert _total(batch_server) == before + 13


def test_failing_row_gives_reason_and_exit_code(tmp_path, capsys, batch_server):
    rows = _write_pairs(tmp_path, 2)
    data = (tmp_path / "l0.png").read_bytes()
    (tmp_path / "broken.png").write_bytes(data[: len(data) // 2])
    rows.append({"id": "broken", "left": "broken.png", "right": "r0.png", "disp_min": -12, "disp_max": 16})
    rows.append({"id": "wide", "left": "l0.png", "right": "r0.png", "disp_min": -500, "disp_max": 16})
    rc, _, err = _batch([_csv(tmp_path / "m.csv", rows), "--url", batch_server.url, "--out", tmp_path / "o"], capsys)
    assert rc == 1
    assert "done 2, skipped 0, failed 2" in err
    assert "FAILED broken: left:" in err and "FAILED wide: HTTP 422" in err and "disp_min -500" in err


def test_resume_after_the_client_is_killed(tmp_path, batch_server):
    rows = _write_pairs(tmp_path, 8, size=192, seed0=20)
    m = _csv(tmp_path / "m.csv", rows)
    out = tmp_path / "out"
    before = _total(batch_server)
    cmd = [
        sys.executable,
        "-m",
        "service.cli",
        "batch",
        str(m),
        "--url",
        batch_server.url,
        "--out",
        str(out),
        "--concurrency",
        "2",
        "--json",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    submitted = 0
    for line in proc.stdout:
        if json.loads(line)["event"] == "submitted":
            submitted += 1
            if submitted == 3:
                break
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    t0 = time.monotonic()
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    events = [json.loads(line) for line in res.stdout.splitlines()]
    assert res.returncode == 0, res.stderr
    summary = events[-1]
    assert summary["done"] + summary["skipped"] == 8 and summary["failed"] == 0
    resumed = {e["row"] for e in events if e["event"] == "resumed"}
    assert resumed, "submitted rows should be resumed, not resubmitted"
    assert _total(batch_server) == before + 8  # nothing submitted twice
    print(f"\nresume: {len(resumed)} resumed, {summary['skipped']} skipped, {time.monotonic() - t0:.1f} s")


def test_server_killed_and_restarted_mid_batch(tmp_path):
    srv = Server(tmp_path / "data", workers=1).start()
    try:
        rows = _write_pairs(tmp_path, 6, size=192, seed0=40)
        m = _csv(tmp_path / "m.csv", rows)
        cmd = [
            sys.executable,
            "-m",
            "service.cli",
            "batch",
            str(m),
            "--url",
            srv.url,
            "--out",
            str(tmp_path / "o"),
            "--concurrency",
            "3",
            "--json",
        ]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for line in proc.stdout:
            if json.loads(line)["event"] == "submitted":
                break
        srv.kill()
        time.sleep(2.0)
        srv.start()
        stdout, stderr = proc.communicate(timeout=600)
        assert proc.returncode == 0, stderr
        summary = json.loads(stdout.splitlines()[-1])
        assert summary["done"] == 6 and summary["retries"] > 0
        with srv.client() as c:
            jobs = c.get("/v1/jobs?limit=100").json()
        assert jobs["total"] == 6 and all(j["status"] == "successful" for j in jobs["jobs"])
    finally:
        srv.stop()


def test_by_reference_paths_under_the_server_root(server, capsys, tmp_path):
    """--server-root: the files are on storage the server shares; paths are sent, not uploads."""
    shared = server.input_root / "batch-ref"
    shared.mkdir()
    rows = _write_pairs(shared, 2, seed0=60)
    m = _csv(shared / "m.csv", rows)
    rc, stdout, _ = _batch(
        [m, "--url", server.url, "--out", tmp_path / "o", "--server-root", server.input_root, "--json"], capsys
    )
    assert rc == 0, stdout
    side = json.loads((tmp_path / "o" / "pair-0" / "job.json").read_text())
    with server.client() as c:
        job = c.get(f"/v1/jobs/{side['job']}").json()
    assert job["parameters"]["inputs"] == {"left": "batch-ref/l0.png", "right": "batch-ref/r0.png"}
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    m2 = _csv(outside / "m.csv", _write_pairs(outside, 1))
    rc, _, err = _batch([m2, "--url", server.url, "--out", tmp_path / "o2", "--server-root", server.input_root], capsys)
    assert rc == 1 and "is not under --server-root" in err
