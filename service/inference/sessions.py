"""onnxruntime sessions set up for production: explicit thread counts, no spinning, full graph
optimisation, a run option that lets the CPU arena shrink, the CUDA provider when present.
Create sessions inside worker processes, never before a fork."""

from __future__ import annotations

import os
import threading
from functools import lru_cache

import numpy as np


def cpu_budget() -> int:
    """Threads for one matcher: ``DEEPSIM_THREADS``, else the CPUs this process may use."""
    env = os.environ.get("DEEPSIM_THREADS")
    if env:
        return max(1, int(env))
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


@lru_cache(maxsize=8)
def session(path: str, threads: int, mtime: float, replica: int = 0):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    providers = ["CPUExecutionProvider"]
    if "CUDAExecutionProvider" in ort.get_available_providers():
        providers.insert(0, "CUDAExecutionProvider")
    return ort.InferenceSession(path, sess_options=so, providers=providers)


_THREAD = threading.local()


def run_options():
    """This thread's run options (made once per thread, not once per call): the arena shrinks
    after each run, so a match's peak follows what it holds."""
    ro = getattr(_THREAD, "run_options", None)
    if ro is None:
        import onnxruntime as ort

        ro = ort.RunOptions()
        ro.add_run_config_entry("memory.enable_memory_arena_shrinkage", "cpu:0")
        _THREAD.run_options = ro
    return ro


def get_session(path, threads: int | None = None, replica: int = 0):
    """The session of a graph file with ``threads`` intra-op threads (None: ``cpu_budget``);
    each ``replica`` is a session of its own, so that callers running at once (a level's two
    views) each have their own thread pool."""
    p = os.fspath(path)
    return session(p, threads or cpu_budget(), os.stat(p).st_mtime, replica)


def run(sess, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
    return sess.run(None, feeds, run_options())
