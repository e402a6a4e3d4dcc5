"""The worker pool on real worker processes: results, failure kinds, cancellation, a lost worker,
and the bounded queue."""

import os
import time
import uuid

import pytest

from service.core.failures import FailureKind
from service.core.request import MatchRequest
from service.jobs.errors import QueueFull, TaskFailed
from service.jobs.pool import Task, WorkerPool


def _ready(pool: WorkerPool, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pool.stats()["ready"] == pool.size:
            return
        time.sleep(0.05)
    raise AssertionError(f"workers not ready: {pool.stats()} {pool.broken}")


@pytest.fixture(scope="module")
def pool():
    p = WorkerPool(workers=1, threads=1, max_tasks=50, queue_size=1)
    p.start()
    _ready(p)
    yield p
    p.shutdown(grace_s=2)


def _start(pool: WorkerPool, task: Task):
    """Submit ``task`` and wait until its worker reports progress; returns its future."""
    started = []
    task.on_progress = lambda f, stage: started.append(f)
    fut = pool.submit(task)
    deadline = time.monotonic() + 60
    while not started and time.monotonic() < deadline:
        time.sleep(0.02)
    assert started, "the task never started"
    return fut


def _task(pair, out, **params) -> Task:
    req = MatchRequest(left=str(pair["left"]), right=str(pair["right"]), out_dir=str(out), model="ncc", **params)
    return Task(id=uuid.uuid4().hex, request=req.model_dump(mode="json"))


def test_a_task_returns_its_metadata_and_reports_progress(pool, small_pair, tmp_path):
    seen = []
    task = _task(small_pair, tmp_path / "o", disp_min=-12, disp_max=16)
    task.on_progress = lambda f, stage: seen.append(f)
    meta = pool.submit(task).result(timeout=120)
    assert meta["disparity_range"] == {"min": -12, "max": 16}
    assert (tmp_path / "o" / "disparity.tif").is_file()
    assert seen and seen == sorted(seen) and 0 <= seen[0] and seen[-1] <= 1.0
    assert pool.models and {m["name"] for m in pool.models} >= {"msaff"}


def test_bad_input_fails_as_input(pool, small_pair, tmp_path):
    task = _task({"left": tmp_path / "missing.png", "right": small_pair["right"]}, tmp_path / "o")
    with pytest.raises(TaskFailed) as info:
        pool.submit(task).result(timeout=120)
    assert info.value.kind == FailureKind.INPUT and "missing.png" in str(info.value)


def test_cancelling_a_running_task_replaces_its_worker(pool, slow_pair, tmp_path):
    task = _task(slow_pair, tmp_path / "o", disp_min=-40, disp_max=40)
    fut = _start(pool, task)
    assert pool.cancel(task.id)
    with pytest.raises(TaskFailed) as info:
        fut.result(timeout=30)
    assert info.value.kind == FailureKind.CANCELLED
    _ready(pool)


def test_a_worker_killed_mid_task_fails_it_as_died(pool, slow_pair, tmp_path):
    fut = _start(pool, _task(slow_pair, tmp_path / "o", disp_min=-40, disp_max=40))
    busy = [w for w in pool._workers if w.task is not None]
    assert busy, "no worker holds the task"
    os.kill(busy[0].process.pid, 9)
    with pytest.raises(TaskFailed) as info:
        fut.result(timeout=60)
    assert info.value.kind == FailureKind.DIED and "exit code" in str(info.value)
    _ready(pool)


def test_the_waiting_queue_is_bounded(pool, slow_pair, small_pair, tmp_path):
    running = _task(slow_pair, tmp_path / "a", disp_min=-40, disp_max=40)
    first = _start(pool, running)
    waiting = pool.submit(_task(small_pair, tmp_path / "b"))  # the one free place
    with pytest.raises(QueueFull) as info:
        pool.submit(_task(small_pair, tmp_path / "c"))
    assert info.value.retry_after >= 1
    assert pool.stats()["queue_full"]
    assert pool.cancel(running.id)
    with pytest.raises(TaskFailed):
        first.result(timeout=30)
    assert waiting.result(timeout=120)["inputs"]["size"] == {"width": 96, "height": 96}


def test_retry_after_is_the_time_one_slot_takes_to_free():
    """With 40 one-second jobs queued on one worker, a full queue has room again in about a
    second, not when it has drained (the former estimate, 7x too long, made the batch client
    wait minutes); the median keeps one slow first task from inflating it."""
    from service.jobs.pool import FIRST_TASK_S, retry_after

    assert retry_after([1.1] * 40, 1) == 2 and retry_after([9.0] + [1.0] * 10, 1) == 1
    assert retry_after([4.0] * 5, 2) == 2 and retry_after([0.2], 4) == 1
    assert retry_after([], 1) == int(FIRST_TASK_S)


def test_an_input_failure_crosses_the_worker_boundary_with_its_field(pool, small_pair, tmp_path):
    """The worker sends the faulty field with the failure (before 2026-12-25 the API parsed it
    back out of the message text); an input failure is ``input``, never ``internal``."""
    task = _task(small_pair, tmp_path / "o", disp_min=-12, disp_max=16)
    task.request.update(model="msaff", similarity="cosine", learned_levels=[0, 9])
    with pytest.raises(TaskFailed) as info:
        pool.submit(task).result(timeout=120)
    assert info.value.kind == FailureKind.INPUT and info.value.field == "learned_levels", str(info.value)
    assert "learned level 9" in str(info.value)
    _ready(pool)


def test_a_broken_installation_is_a_config_failure_not_the_clients():
    """A models folder, card or graph that is missing or damaged is the server's fault: kind
    ``config`` (HTTP 500, CLI exit 2), not the client's ``input`` (422)."""
    from service.core.failures import describe
    from service.core.request import RequestError
    from service.inference.registry import ModelError, ModelsBroken

    broken = describe(ModelsBroken("model 'msaff': msaff.onnx does not match the SHA-256 of its card"))
    assert broken.kind == FailureKind.CONFIG and broken.exit_code == 2 and broken.field is None
    unknown = describe(ModelError("unknown model 'nope'; available: ncc"))
    assert (unknown.kind, unknown.field) == (FailureKind.INPUT, "model")
    assert describe(RequestError.one("p2", "p2 'inf' is not a finite number")).field == "p2"
