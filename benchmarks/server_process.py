"""A real ``deepsim serve`` process on a loopback port, for the HTTP tests and benchmarks."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    def __init__(self, data_dir: Path, **settings):
        self.data_dir = Path(data_dir)
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.env = dict(os.environ)
        self.env.update(
            {
                "DEEPSIM_HOST": "127.0.0.1",
                "DEEPSIM_PORT": str(self.port),
                "DEEPSIM_DATA_DIR": str(self.data_dir),
                "DEEPSIM_CPU_BUDGET": "2",
                "DEEPSIM_WORKERS": "1",
                "DEEPSIM_SHUTDOWN_GRACE_S": "2",
            }
        )
        self.env.update({f"DEEPSIM_{k.upper()}": str(v) for k, v in settings.items()})
        self.proc: subprocess.Popen | None = None
        #: the command that serves (default: this interpreter's ``service.cli serve``)
        self.command = [sys.executable, "-m", "service.cli", "serve"]
        self.cwd: Path | None = None
        self.log = self.data_dir.parent / f"server-{self.port}.log"

    def start(self, ready_timeout: float = 90.0) -> Server:
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log, "ab")
        self.proc = subprocess.Popen(
            self.command, env=self.env, cwd=self.cwd, stdout=self._log, stderr=subprocess.STDOUT
        )
        deadline = time.monotonic() + ready_timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}:\n{self.log.read_text()[-3000:]}")
            try:
                if httpx.get(self.url + "/readyz", timeout=2).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise RuntimeError(f"server not ready in {ready_timeout} s:\n{self.log.read_text()[-3000:]}")

    def client(self, **kw) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=kw.pop("timeout", 120), **kw)

    def kill(self) -> None:
        """SIGKILL, as a crash would."""
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)

    def rss_bytes(self) -> int:
        """Resident memory of the server and its worker processes together."""
        import psutil

        if self.proc is None:
            return 0
        try:
            root = psutil.Process(self.proc.pid)
            procs = [root, *root.children(recursive=True)]
        except psutil.NoSuchProcess:
            return 0
        total = 0
        for p in procs:
            try:
                total += p.memory_info().rss
            except psutil.NoSuchProcess:
                pass
        return total

    def stop(self, wait_s: float = 30.0) -> None:
        """SIGTERM, then up to ``wait_s`` seconds for the server to drain and exit before SIGKILL."""
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(wait_s)
            except subprocess.TimeoutExpired:
                self.kill()
        if hasattr(self, "_log"):
            self._log.close()


class RedisProcess:
    """A private redis-server on a loopback port (no persistence)."""

    def __init__(self, directory: Path):
        import shutil

        exe = shutil.which("redis-server")
        if exe is None:
            raise RuntimeError("redis-server not found: install it (Debian: apt-get install redis-server)")
        self.port = free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.proc = subprocess.Popen(
            [
                exe,
                "--port",
                str(self.port),
                "--bind",
                "127.0.0.1",
                "--save",
                "",
                "--appendonly",
                "no",
                "--dir",
                str(directory),
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        import redis

        for _ in range(100):
            try:
                redis.Redis.from_url(self.url).ping()
                return
            except redis.ConnectionError:
                time.sleep(0.1)
        raise RuntimeError("redis-server did not start")

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(10)


class CeleryCluster:
    """API replicas and Celery workers (``deepsim worker``) on one Redis and one shared data folder."""

    def __init__(self, root: Path, redis_url: str, **settings):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.env = {"backend": "celery", "redis_url": redis_url, **settings}
        self.data = self.root / "shared"
        self.workers: dict[str, subprocess.Popen] = {}
        self.apis: list[Server] = []

    def start_worker(self, name: str, processes: int = 1, threads: int = 1) -> None:
        env = dict(os.environ)
        env.update({f"DEEPSIM_{k.upper()}": str(v) for k, v in self.env.items()})
        env.update(
            {
                "DEEPSIM_DATA_DIR": str(self.data),
                "DEEPSIM_WORKERS": str(processes),
                "DEEPSIM_CPU_BUDGET": str(processes * threads),
            }
        )
        log = open(self.root / f"{name}.log", "ab")
        self.workers[name] = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "worker", "--name", f"{name}@test"],
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )

    def start_api(self, **extra) -> Server:
        srv = Server(self.data, **self.env, **extra)
        srv.log = self.root / f"api-{srv.port}.log"
        srv.start()
        self.apis.append(srv)
        return srv

    def wait_workers(self, n: int, timeout: float = 90.0) -> None:
        deadline = time.monotonic() + timeout
        ready = None
        while time.monotonic() < deadline:
            ready = httpx.get(self.apis[0].url + "/readyz", timeout=10).json()
            if ready["workers"]["workers"] >= n:
                return
            time.sleep(0.5)
        raise RuntimeError(f"{n} Celery worker(s) not seen: {ready}")

    def worker_jobs(self, name: str, message: str = "match done") -> set[str]:
        """Job ids a worker's JSON log reports with ``message``."""
        import json

        out = set()
        for line in (self.root / f"{name}.log").read_text().splitlines():
            if line.startswith("{"):
                rec = json.loads(line)
                if rec.get("message") == message and rec.get("job_id"):
                    out.add(rec["job_id"])
        return out

    def kill_worker(self, name: str) -> None:
        """SIGKILL the worker and its pool processes, as a machine loss would."""
        proc = self.workers.pop(name)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)

    def stop(self) -> None:
        for srv in self.apis:
            srv.stop()
        for proc in self.workers.values():
            try:
                os.killpg(proc.pid, signal.SIGTERM)
                proc.wait(20)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        self.workers.clear()
