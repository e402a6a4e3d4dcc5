"""The worker process: loads the models once, then runs matches sent by the pool.

Started with the spawn method, so onnxruntime and the thread pools are created here and never
inherited across a fork. Heavy imports happen inside ``main`` after the thread limits are set.
"""

from __future__ import annotations

import os
import signal
import sys
import time


def _die_with_parent() -> None:
    """Linux: the kernel kills this process when the server process dies (even by SIGKILL)."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        except OSError:
            pass


def limit_threads(threads: int) -> None:
    """Thread counts for onnxruntime (DEEPSIM_THREADS) and the BLAS and OpenMP pools; call before
    NumPy and onnxruntime load (children started afterwards inherit them)."""
    for var in ("DEEPSIM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(threads)


def main(conn, threads: int, models_dir: str | None, log_level: str, max_tasks: int) -> None:
    """Serve tasks from ``conn`` until told to stop (None) or ``max_tasks`` are done."""
    _die_with_parent()
    parent = os.getppid()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the server handles Ctrl-C and stops us itself
    limit_threads(threads)
    if models_dir:
        os.environ["DEEPSIM_MODELS_DIR"] = models_dir

    import logging

    from service.core import logs

    logs.configure(log_level)
    log = logging.getLogger("deepsim.worker")
    from service.core.failures import describe
    from service.core.request import FILE_FIELDS, MatchRequest
    from service.inference import registry, sessions
    from service.io.bundle import write_zip
    from service.jobs.protocol import Broken, Done, Failed, Progress, Ready, TaskMessage
    from service.pipeline.kernels import warmup
    from service.run import run_match

    models = []
    try:
        warmup()  # the numba kernels, from their disk cache or compiled: no task pays it
        for name, card in registry.discover().items():
            registry.verify(card)
            for path in card.graphs():
                sessions.get_session(path, threads)
            models.append({"name": name, "sha256": card.sha256})
    except Exception as exc:  # a broken model must make the worker not ready, not crash silently
        conn.send(Broken(os.getpid(), f"{type(exc).__name__}: {exc}"))
        return
    conn.send(Ready(os.getpid(), models))
    log.info("worker ready", extra={"pid": os.getpid(), "threads": threads})

    for _ in range(max_tasks):
        try:
            task = conn.recv()
        except EOFError:
            return
        if task is None:
            return
        assert isinstance(task, TaskMessage)
        tid = task.id
        token = logs.job_id.set(task.job_id)
        log.info("match started", extra={"task": tid})
        last = [0.0, ""]

        def progress(fraction: float, stage: str, last=last, tid=tid) -> None:
            now = time.monotonic()
            if stage != last[1] or now - last[0] > 0.25 or fraction >= 1.0:
                last[0], last[1] = now, stage
                if os.getppid() != parent:
                    os._exit(1)
                try:
                    conn.send(Progress(tid, float(fraction), stage))
                except OSError:
                    os._exit(1)

        try:
            request = MatchRequest.model_validate(task.request)
            meta = run_match(request, progress=progress, max_pixels=task.max_pixels)
            if task.bundle:
                write_zip(request.out_dir)
            log.info("match done", extra={"task": tid, "seconds": meta["timings_s"].get("total")})
            conn.send(Done(tid, meta))
        except Exception as exc:
            failure = describe(exc, {f: task.request.get(f) for f in FILE_FIELDS})
            if failure.kind == "internal":
                log.exception("task failed")
            conn.send(Failed(tid, failure.kind, failure.message, failure.field, failure.code))
        finally:
            logs.job_id.reset(token)
