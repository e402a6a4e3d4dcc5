"""HTTP service throughput and latency for small pairs at 1, 4 and 16 concurrent clients,
the overhead of HTTP against the command line on the same pair, and peak memory.

Run: ``python -m benchmarks.http_load [--size 256] [--workers N] [--clients 1 4 16]``. It starts a real
``deepsim serve`` (shipped defaults unless --workers is given) on a loopback port.
Clients that get 429 wait for Retry-After (at most 1 s) and retry: those count as retries.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import imagecodecs
import numpy as np

from benchmarks.server_process import Server
from service.core.settings import Settings
from service.run import MatchRequest, run_match
from service.synthetic import random_dot_scene


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--workers", type=int, help="worker processes (default: the service's default)")
    ap.add_argument("--requests", type=int, default=48, help="requests per concurrency level")
    ap.add_argument("--model", default="ncc")
    ap.add_argument("--clients", type=int, nargs="+", default=[1, 4, 16], help="concurrency levels (default 1 4 16)")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="deepsim-http-"))
    left, right = random_dot_scene(args.size, seed=7).as_uint(8)
    for name, im in (("left", left), ("right", right)):
        imagecodecs.imwrite(str(tmp / f"{name}.png"), im)
    form = {"disp_min": "-12", "disp_max": "16", "model": args.model}
    files = {n: (f"{n}.png", (tmp / f"{n}.png").read_bytes()) for n in ("left", "right")}

    # the in-process and command-line references use the threads one server worker gets
    threads = Settings(**({"workers": args.workers} if args.workers else {})).threads_per_worker
    os.environ["DEEPSIM_THREADS"] = str(threads)
    req = MatchRequest(
        left=str(tmp / "left.png"),
        right=str(tmp / "right.png"),
        out_dir=str(tmp / "inproc"),
        disp_min=-12,
        disp_max=16,
        model=args.model,
    )
    run_match(req)
    inproc = statistics.median(run_match(req)["timings_s"]["total"] for _ in range(5))
    cli = []
    for _ in range(3):
        t = time.perf_counter()
        subprocess.run(
            [
                sys.executable,
                "-m",
                "service.cli",
                "match",
                req.left,
                req.right,
                "--out",
                str(tmp / "cli"),
                "--disp-min",
                "-12",
                "--disp-max",
                "16",
                "--model",
                args.model,
                "--quiet",
            ],
            check=True,
        )
        cli.append(time.perf_counter() - t)

    extra = {"workers": args.workers} if args.workers else {}
    srv = Server(tmp / "data", **extra)
    if not args.workers:
        srv.env.pop("DEEPSIM_WORKERS", None)  # the shipped default
    srv.env.pop("DEEPSIM_CPU_BUDGET", None)
    srv.start()
    peak = [0]
    done = threading.Event()

    def sample():
        while not done.is_set():
            peak[0] = max(peak[0], srv.rss_bytes())
            time.sleep(0.05)

    threading.Thread(target=sample, daemon=True).start()
    try:
        with srv.client() as c:
            c.post("/v1/match", files=files, data=form).raise_for_status()  # warm the worker
            workers = c.get("/readyz").json()["workers"]
        print(
            f"pair {args.size}x{args.size}, model {args.model}, server workers {workers['workers']} x "
            f"{workers['threads_per_worker']} threads, queue {workers['queue_size']}"
        )
        print(
            f"in-process run_match ({threads} thread(s), as a worker): {inproc * 1000:.0f} ms; `deepsim match` "
            f"command: {statistics.median(cli) * 1000:.0f} ms (includes interpreter start)"
        )
        print(f"{'clients':>7} {'req/s':>7} {'p50 ms':>8} {'p95 ms':>8} {'p99 ms':>8} {'429s':>5}")
        for clients in args.clients:
            lat: list[float] = []
            retries = [0]
            lock = threading.Lock()
            per_client = max(1, args.requests // clients)

            def client(_, per_client=per_client, lat=lat, lock=lock, retries=retries):
                with srv.client() as c:
                    for _ in range(per_client):
                        t = time.perf_counter()
                        while True:
                            r = c.post("/v1/match", files=files, data=form)
                            if r.status_code != 429:
                                break
                            with lock:
                                retries[0] += 1
                            time.sleep(min(1.0, float(r.headers.get("retry-after", "1"))))
                        r.raise_for_status()
                        with lock:
                            lat.append(time.perf_counter() - t)

            t0 = time.perf_counter()
            with cf.ThreadPoolExecutor(clients) as ex:
                list(ex.map(client, range(clients)))
            wall = time.perf_counter() - t0
            ms = [1000 * v for v in lat]
            print(
                f"{clients:>7} {len(lat) / wall:7.2f} {_pct(ms, 50):8.0f} {_pct(ms, 95):8.0f} {_pct(ms, 99):8.0f} "
                f"{retries[0]:>5}"
            )
            if clients == 1:
                p50 = _pct(lat, 50)
                print(
                    f"        HTTP overhead at 1 client: {1000 * (p50 - inproc):.0f} ms over in-process "
                    f"({p50 / inproc:.2f}x); the command line takes "
                    f"{statistics.median(cli) / p50:.1f}x the HTTP latency"
                )
        print(f"peak RSS of server + workers: {peak[0] / 2**20:.0f} MiB")
    finally:
        done.set()
        srv.stop()


if __name__ == "__main__":
    main()
