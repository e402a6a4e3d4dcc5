"""The SQLite job store: the state machine every job goes through, idempotency and recovery."""

import threading

import pytest

from service.jobs.store import IdempotencyConflict, JobStore


@pytest.fixture
def store(tmp_path):
    s = JobStore(tmp_path / "jobs.sqlite")
    yield s
    s.close()


def test_a_job_runs_from_accepted_to_successful(store):
    job, created = store.create({"request": {"left": "l"}})
    assert created and job.status == "accepted" and job.attempts == 0
    assert store.mark_running(job.id)
    assert not store.mark_running(job.id)  # only an accepted job starts
    store.set_progress(job.id, 42.123, "level 0 sgm")
    got = store.get(job.id)
    assert (got.status, got.progress, got.stage, got.attempts) == ("running", 42.12, "level 0 sgm", 1)
    assert store.finish(job.id, "successful", result={"metadata": {"x": 1}})
    got = store.get(job.id)
    assert (got.status, got.progress, got.stage, got.result) == ("successful", 100, "done", {"metadata": {"x": 1}})
    assert got.finished is not None and got.params == {"request": {"left": "l"}}
    assert not store.finish(job.id, "failed", error="late")  # a finished job stays finished


def test_a_dismissed_job_cannot_finish_or_progress(store):
    job, _ = store.create({})
    store.mark_running(job.id)
    assert store.dismiss(job.id) and not store.dismiss(job.id)
    store.set_progress(job.id, 50, "x")
    assert not store.finish(job.id, "successful")
    assert store.get(job.id).status == "dismissed"


def test_idempotency_key_returns_the_same_job_or_refuses_another_request(store):
    a, created = store.create({"n": 1}, idempotency_key="k", fingerprint="f1")
    b, again = store.create({"n": 1}, idempotency_key="k", fingerprint="f1")
    assert created and not again and a.id == b.id
    with pytest.raises(IdempotencyConflict) as info:
        store.create({"n": 2}, idempotency_key="k", fingerprint="f2")
    assert info.value.job.id == a.id
    store.delete(a.id)  # never admitted: the key is free again
    c, created = store.create({"n": 2}, idempotency_key="k", fingerprint="f2")
    assert created and c.id != a.id


def test_concurrent_creates_with_one_key_make_one_job(store):
    ids, lock = [], threading.Lock()

    def create():
        job, _ = store.create({}, idempotency_key="same", fingerprint="f")
        with lock:
            ids.append(job.id)

    threads = [threading.Thread(target=create) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(set(ids)) == 1 and store.counts()["accepted"] == 1


def test_list_is_newest_first_with_totals_and_status_filter(store):
    jobs = [store.create({"i": i})[0] for i in range(5)]
    store.mark_running(jobs[1].id)
    page, total = store.list(limit=2)
    assert total == 5 and [j.id for j in page] == [jobs[4].id, jobs[3].id]
    page, total = store.list(limit=2, offset=4)
    assert [j.id for j in page] == [jobs[0].id]
    running, total = store.list(status="running")
    assert total == 1 and running[0].id == jobs[1].id
    assert store.counts() == {"accepted": 4, "running": 1, "successful": 0, "failed": 0, "dismissed": 0}


def test_recover_requeues_interrupted_jobs_until_their_attempts_run_out(store):
    fresh, _ = store.create({})
    tired, _ = store.create({})
    store.mark_running(fresh.id)
    for _ in range(3):  # three runs, each interrupted
        store.mark_running(tired.id)
        store.requeue(tired.id, "worker lost")
    store.mark_running(tired.id)
    queued, failed = store.recover(max_attempts=3)
    assert queued == [fresh.id] and failed == [tired.id]
    assert store.get(fresh.id).status == "accepted"
    assert store.get(tired.id).status == "failed" and store.get(tired.id).error


def test_state_survives_reopening(tmp_path):
    s = JobStore(tmp_path / "jobs.sqlite")
    job, _ = s.create({"a": 1}, idempotency_key="k")
    s.mark_running(job.id)
    s.close()
    s2 = JobStore(tmp_path / "jobs.sqlite")
    try:
        got = s2.by_key("k")
        assert got.id == job.id and got.status == "running" and got.attempts == 1
    finally:
        s2.close()
