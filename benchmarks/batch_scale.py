"""The batch client over the Celery scale-out: throughput of a batch of small pairs with 1 and
2 Celery workers, a worker and the API killed mid-batch, and the client's resume on a rerun.

Run: ``python -m benchmarks.batch_scale [--pairs 50] [--size 128]``. Needs redis-server on PATH.
Everything runs on this machine: a private Redis, ``deepsim serve`` with DEEPSIM_BACKEND=celery,
and ``deepsim worker`` processes (one process, one thread each).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import imagecodecs
import redis

from benchmarks.server_process import CeleryCluster, RedisProcess
from service.client import manifest
from service.client.batch import BatchRunner, Options
from service.client.report import Reporter
from service.synthetic import random_dot_scene


class _Quiet(Reporter):
    def __init__(self):
        super().__init__()
        self.done = 0

    def _line(self, text: str) -> None:
        pass

    def finished(self, outcome) -> None:
        self.done += 1


def _pairs(root: Path, n: int, size: int) -> Path:
    rows = []
    for i in range(n):
        left, right = random_dot_scene(size, seed=100 + i).as_uint(8)
        imagecodecs.imwrite(str(root / f"l{i}.png"), left)
        imagecodecs.imwrite(str(root / f"r{i}.png"), right)
        rows.append({"id": f"p{i:03d}", "left": f"l{i}.png", "right": f"r{i}.png", "disp_min": -12, "disp_max": 16})
    m = root / "manifest.jsonl"
    m.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return m


def _run(url: str, rows, out: Path, concurrency: int, reporter=None):
    runner = BatchRunner(Options(url=url, out=out, concurrency=concurrency), reporter or _Quiet())
    try:
        return runner.run(rows)
    finally:
        runner.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--pairs", type=int, default=50)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--concurrency", type=int, default=8)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="deepsim-batch-"))
    rows = manifest.load(_pairs(tmp, args.pairs, args.size))
    red = RedisProcess(tmp)
    rates = {}
    try:
        for n in (1, 2):
            redis.Redis.from_url(red.url).flushdb()
            cluster = CeleryCluster(tmp / f"cluster{n}", red.url, visibility_timeout_s=20)
            try:
                for i in range(n):
                    cluster.start_worker(f"w{i + 1}")
                api = cluster.start_api()
                cluster.wait_workers(n)
                out = tmp / f"out{n}"
                s = _run(api.url, rows, out, args.concurrency)
                rates[n] = args.pairs / s.seconds
                print(
                    f"{n} worker(s): {args.pairs} pairs {args.size}x{args.size} in {s.seconds:.1f} s = "
                    f"{rates[n]:.2f} pairs/s (done {s.count('done')}, failed {s.count('failed')}, "
                    f"retried calls {s.retries})"
                )
                if n == 2:
                    t = time.monotonic()
                    again = _run(api.url, rows, out, args.concurrency)
                    print(
                        f"rerun (resume): skipped {again.count('skipped')}, done {again.count('done')}, "
                        f"{time.monotonic() - t:.2f} s"
                    )
            finally:
                cluster.stop()
        print(f"ratio 2 workers / 1 worker: {rates[2] / rates[1]:.2f}")

        # kills mid-batch: one worker (SIGKILL of its process group), then the API (SIGKILL, restart)
        redis.Redis.from_url(red.url).flushdb()
        cluster = CeleryCluster(tmp / "cluster-kill", red.url, visibility_timeout_s=20)
        try:
            cluster.start_worker("w1")
            cluster.start_worker("w2")
            api = cluster.start_api()
            cluster.wait_workers(2)
            rep = _Quiet()
            result: dict[str, Any] = {}
            th = threading.Thread(
                target=lambda: result.update(s=_run(api.url, rows, tmp / "out-kill", args.concurrency, rep))
            )
            t0 = time.monotonic()
            th.start()
            while rep.done < args.pairs // 5:
                time.sleep(0.05)
            cluster.kill_worker("w1")
            print(f"killed worker w1 at {time.monotonic() - t0:.1f} s ({rep.done} rows done)")
            while rep.done < args.pairs // 2:
                time.sleep(0.05)
            api.kill()
            print(f"killed the API at {time.monotonic() - t0:.1f} s ({rep.done} rows done); restarting it in 2 s")
            time.sleep(2.0)
            api.start()
            th.join()
            s = result["s"]
            jobs = httpx.get(api.url + "/v1/jobs?limit=500", timeout=30).json()
            statuses: dict[str, int] = {}
            for j in jobs["jobs"]:
                statuses[j["status"]] = statuses.get(j["status"], 0) + 1
            reruns = sum(j["attempts"] > 1 for j in jobs["jobs"])
            print(
                f"batch with kills: done {s.count('done')}, failed {s.count('failed')} in {s.seconds:.1f} s; "
                f"retried calls {s.retries}; server jobs {jobs['total']} {statuses}; jobs run twice {reruns}"
            )
        finally:
            cluster.stop()
    finally:
        red.stop()


if __name__ == "__main__":
    main()
