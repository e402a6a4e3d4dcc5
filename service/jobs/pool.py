"""A pool of spawned worker processes fed by one dispatcher thread.

Why not ``multiprocessing.Pool``: a running task must be cancellable (its process is killed
and replaced), a dead worker must be noticed and its task reported, and the waiting queue must
be bounded so that callers can answer 429. Each worker has its own pipe; the dispatcher waits
on all of them.
"""

from __future__ import annotations

import collections
import concurrent.futures as cf
import logging
import math
import multiprocessing as mp
import statistics
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess

from service.core.failures import FailureKind
from service.jobs import worker as worker_module
from service.jobs.errors import QueueFull, TaskFailed
from service.jobs.protocol import Broken, Done, Failed, Progress, Ready, TaskMessage, WorkerMessage

log = logging.getLogger("deepsim.pool")
_ctx = mp.get_context("spawn")


#: the task time assumed before any task has finished, seconds
FIRST_TASK_S = 5.0


def retry_after(durations: list[float], workers: int) -> int:
    """Seconds until a slot of a full queue frees: the median recent task time over the workers
    that run in parallel (``FIRST_TASK_S`` before any has finished), at least 1."""
    typical = statistics.median(durations) if durations else FIRST_TASK_S
    return max(1, math.ceil(typical / max(1, workers)))


@dataclass
class Task:
    id: str
    request: dict
    max_pixels: int | None = None
    job_id: str | None = None
    #: also write bundle.zip next to the outputs
    bundle: bool = False
    #: called in the dispatcher thread with (fraction 0..1, stage)
    on_progress: Callable[[float, str], None] | None = None
    #: called before the task is sent; False skips it (e.g. the job was dismissed meanwhile)
    on_start: Callable[[], bool] | None = None
    future: cf.Future = field(default_factory=cf.Future)
    submitted: float = field(default_factory=time.monotonic)
    started: float | None = None


@dataclass
class _Worker:
    process: BaseProcess
    conn: Connection
    ready: bool = False
    task: Task | None = None
    done: int = 0
    retiring: bool = False
    retired_at: float | None = None


def _settle(future: cf.Future, result=None, exc: BaseException | None = None) -> None:
    """Set a future once; a second outcome (a task cancelled as it finished) is dropped."""
    try:
        if exc is not None:
            future.set_exception(exc)
        else:
            future.set_result(result)
    except cf.InvalidStateError:
        pass


class WorkerPool:
    def __init__(
        self,
        workers: int,
        threads: int,
        max_tasks: int,
        queue_size: int,
        models_dir: str | None = None,
        log_level: str = "INFO",
    ):
        self.size, self.threads, self.max_tasks, self.queue_size = workers, threads, max_tasks, queue_size
        self.models_dir, self.log_level = models_dir, log_level
        self._workers: list[_Worker] = []
        self._pending: collections.deque[Task] = collections.deque()
        self._lock = threading.Lock()
        self._wake_r, self._wake_w = _ctx.Pipe(duplex=False)
        self._stopping = False
        self._draining = False
        self._thread = threading.Thread(target=self._loop, name="deepsim-dispatcher", daemon=True)
        self.models: list[dict] = []
        self.broken: str | None = None
        self._durations: collections.deque[float] = collections.deque(maxlen=50)

    # -- public -------------------------------------------------------------
    def start(self) -> None:
        for _ in range(self.size):
            self._spawn()
        self._thread.start()

    def submit(self, task: Task, force: bool = False) -> cf.Future:
        """Queue a task; raises QueueFull when ``queue_size`` tasks already wait (unless ``force``)."""
        with self._lock:
            if self._draining:
                raise TaskFailed(FailureKind.STOPPED, "the server is stopping")
            if not force and len(self._pending) >= self.queue_size:
                raise QueueFull(self.retry_after())
            self._pending.append(task)
        self._wake()
        return task.future

    def cancel(self, task_id: str) -> bool:
        """Drop a waiting task or kill the worker running it; True if it was found."""
        with self._lock:
            for t in self._pending:
                if t.id == task_id:
                    self._pending.remove(t)
                    t.future.cancel()
                    return True
            for w in self._workers:
                if w.task is not None and w.task.id == task_id:
                    task, w.task = w.task, None
                    w.process.kill()
                    w.retiring = True
                    _settle(task.future, exc=TaskFailed(FailureKind.CANCELLED, "cancelled"))
                    self._wake()
                    return True
        return False

    def retry_after(self) -> int:
        """Seconds until a full queue has room again: one task's time over the workers (the
        median of the recent tasks, robust to a first slow one), not the time to drain it all,
        which overestimated about 7x."""
        return retry_after(list(self._durations), self.size)

    def stats(self) -> dict:
        with self._lock:
            alive = sum(w.process.is_alive() and not w.retiring for w in self._workers)
            return {
                "workers": self.size,
                "alive": alive,
                "ready": sum(w.ready and w.process.is_alive() and not w.retiring for w in self._workers),
                "busy": sum(w.task is not None for w in self._workers),
                "pending": len(self._pending),
                "queue_size": self.queue_size,
                "queue_full": len(self._pending) >= self.queue_size,
                "threads_per_worker": self.threads,
            }

    def shutdown(self, grace_s: float = 30.0) -> None:
        """Stop taking tasks, let running ones finish for ``grace_s`` seconds, then kill."""
        with self._lock:
            self._draining = True  # the dispatcher still collects results, but starts nothing new
            pending = list(self._pending)
            self._pending.clear()
        for t in pending:
            t.future.cancel()
        deadline = time.monotonic() + grace_s
        while time.monotonic() < deadline and any(w.task for w in self._workers):
            time.sleep(0.1)
        self._stopping = True
        self._wake()
        self._thread.join(timeout=5)
        for w in self._workers:
            if w.task is not None:
                _settle(w.task.future, exc=TaskFailed(FailureKind.STOPPED, "server stopped while the task ran"))
            try:
                w.conn.send(None)
            except OSError:
                pass
        for w in self._workers:
            w.process.join(timeout=2)
            if w.process.is_alive():
                w.process.kill()
                w.process.join(timeout=2)

    # -- dispatcher ---------------------------------------------------------
    def _wake(self) -> None:
        try:
            self._wake_w.send(b"")
        except OSError:
            pass

    def _spawn(self) -> None:
        parent_conn, child_conn = _ctx.Pipe()
        p = _ctx.Process(
            target=worker_module.main,
            args=(child_conn, self.threads, self.models_dir, self.log_level, self.max_tasks),
            name="deepsim-worker",
            daemon=True,
        )
        p.start()
        child_conn.close()
        self._workers.append(_Worker(p, parent_conn))

    def _loop(self) -> None:
        while not self._stopping:
            conns: list[Connection] = [w.conn for w in self._workers] + [self._wake_r]
            try:
                ready = wait(conns, timeout=0.5)
            except OSError:
                ready = []
            for c in ready:
                if c is self._wake_r:
                    while self._wake_r.poll():
                        self._wake_r.recv()
                    continue
                w = next((w for w in self._workers if w.conn is c), None)
                if w is not None:
                    self._receive(w)
            self._reap()
            if not self._stopping and not self._draining:
                self._assign()

    def _receive(self, w: _Worker) -> None:
        try:
            while w.conn.poll():
                self._handle(w, w.conn.recv())
        except (EOFError, OSError):
            w.retiring = True  # the process is gone or going; _reap replaces it

    def _handle(self, w: _Worker, msg: WorkerMessage) -> None:
        if isinstance(msg, Ready):
            w.ready = True
            self.models = msg.models
            self.broken = None
            return
        if isinstance(msg, Broken):
            self.broken = msg.reason
            log.error("worker cannot load the models", extra={"reason": msg.reason})
            w.retiring = True
            return
        task = w.task
        if task is None or msg.task != task.id:
            return  # a late message of a cancelled task
        if isinstance(msg, Progress):
            if task.on_progress:
                try:
                    task.on_progress(msg.fraction, msg.stage)
                except Exception:
                    log.exception("progress callback failed")
            return
        with self._lock:
            if w.task is not task:
                return
            w.task = None
            w.done += 1
            if w.done >= self.max_tasks:
                w.retiring = True  # the worker exits by itself after max_tasks
        if task.started is not None:
            self._durations.append(time.monotonic() - task.started)
        if isinstance(msg, Done):
            _settle(task.future, result=msg.metadata)
        elif isinstance(msg, Failed):
            _settle(task.future, exc=TaskFailed(msg.kind, msg.message, msg.field, msg.code))

    def _reap(self) -> None:
        """Replace workers that died, were killed (cancel) or retired after ``max_tasks``."""
        for w in list(self._workers):
            if w.process.is_alive():
                if not w.retiring or w.task is not None:
                    continue
                if w.retired_at is None:
                    w.retired_at = time.monotonic()
                w.process.join(timeout=0.05)
                if w.process.is_alive():
                    if w.done >= self.max_tasks and time.monotonic() - w.retired_at < 5.0:
                        continue  # exiting by itself
                    w.process.kill()
                    w.process.join(timeout=2)
            with self._lock:
                task, w.task = w.task, None
                self._workers.remove(w)
            if task is not None:
                _settle(
                    task.future,
                    exc=TaskFailed(
                        FailureKind.DIED, f"worker process died (exit code {w.process.exitcode}) while matching"
                    ),
                )
            try:
                w.conn.close()
            except OSError:
                pass
            if self.broken and not w.ready:
                time.sleep(1.0)  # do not spin on a model that cannot load
            if not self._stopping and not self._draining:
                self._spawn()

    def _assign(self) -> None:
        while True:
            with self._lock:
                idle = next(
                    (
                        w
                        for w in self._workers
                        if w.ready and w.task is None and not w.retiring and w.process.is_alive()
                    ),
                    None,
                )
                if idle is None or not self._pending:
                    return
                task = self._pending.popleft()
            if task.future.cancelled():
                continue
            if task.on_start is not None and not task.on_start():
                task.future.cancel()
                continue
            msg = TaskMessage(task.id, task.request, task.max_pixels, task.job_id, task.bundle)
            with self._lock:
                idle.task = task
            task.started = time.monotonic()
            try:
                idle.conn.send(msg)
            except OSError:
                idle.retiring = True
