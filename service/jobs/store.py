"""Job state in SQLite (WAL) under the service's data directory.

A job's status moves accepted -> running -> successful | failed; DELETE makes it dismissed
(and removes its files). Statuses are the OGC API - Processes ones.
"""

from __future__ import annotations

import builtins
import datetime as _dt
import json
import sqlite3
import threading
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

from service.core import strict_json

STATUSES = ("accepted", "running", "successful", "failed", "dismissed")
FINAL = ("successful", "failed", "dismissed")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    id TEXT NOT NULL UNIQUE,
    status TEXT NOT NULL,
    stage TEXT NOT NULL DEFAULT 'queued',
    progress REAL NOT NULL DEFAULT 0,
    created TEXT NOT NULL,
    started TEXT,
    finished TEXT,
    error TEXT,
    attempts INTEGER NOT NULL DEFAULT 0,
    params TEXT NOT NULL,
    idempotency_key TEXT UNIQUE,
    fingerprint TEXT,
    result TEXT
);
CREATE INDEX IF NOT EXISTS jobs_status ON jobs(status);
"""


def now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")


@dataclass
class Job:
    id: str
    status: str
    params: dict
    created: str
    stage: str = "queued"
    progress: float = 0.0
    started: str | None = None
    finished: str | None = None
    error: str | None = None
    attempts: int = 0
    idempotency_key: str | None = None
    fingerprint: str | None = None
    result: dict = field(default_factory=dict)

    @classmethod
    def _from_row(cls, row: sqlite3.Row) -> Job:
        return cls(
            id=row["id"],
            status=row["status"],
            params=json.loads(row["params"]),
            created=row["created"],
            stage=row["stage"],
            progress=row["progress"],
            started=row["started"],
            finished=row["finished"],
            error=row["error"],
            attempts=row["attempts"],
            idempotency_key=row["idempotency_key"],
            fingerprint=row["fingerprint"],
            result=json.loads(row["result"]) if row["result"] else {},
        )


class Store(Protocol):
    """What the routes and the backends use of a job store (``JobStore``, ``RedisJobStore``)."""

    def get(self, job_id: str) -> Job | None: ...
    def by_key(self, key: str) -> Job | None: ...
    def list(self, limit: int = 20, offset: int = 0, status: str | None = None) -> tuple[builtins.list[Job], int]: ...
    def counts(self) -> dict[str, int]: ...
    def delete(self, job_id: str) -> None: ...
    def close(self) -> None: ...


class IdempotencyConflict(Exception):
    """The Idempotency-Key was used before for a different request."""

    def __init__(self, job: Job):
        super().__init__(job.id)
        self.job = job


class JobStore:
    """Thread-safe access to ``jobs.sqlite``; every call is one short transaction."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None, timeout=30)
        self._db.row_factory = sqlite3.Row
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.executescript(_SCHEMA)

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def _one(self, sql: str, args: tuple = ()) -> sqlite3.Row | None:
        with self._lock:
            return self._db.execute(sql, args).fetchone()

    def _exec(self, sql: str, args: tuple = ()) -> int:
        with self._lock:
            return self._db.execute(sql, args).rowcount

    def create(
        self,
        params: dict,
        idempotency_key: str | None = None,
        fingerprint: str | None = None,
        job_id: str | None = None,
    ) -> tuple[Job, bool]:
        """Insert an accepted job; with a known ``idempotency_key`` return that job instead.

        Returns (job, created). Raises IdempotencyConflict when the key was used for a request
        with another fingerprint.
        """
        job = Job(
            id=job_id or uuid.uuid4().hex,
            status="accepted",
            params=params,
            created=now(),
            idempotency_key=idempotency_key,
            fingerprint=fingerprint,
        )
        try:
            self._exec(
                "INSERT INTO jobs (id, status, created, params, idempotency_key, fingerprint) VALUES (?,?,?,?,?,?)",
                (job.id, job.status, job.created, strict_json.dumps(params), idempotency_key, fingerprint),
            )
            return job, True
        except sqlite3.IntegrityError:
            if idempotency_key is None:
                raise
            existing = self.by_key(idempotency_key)
            if existing is None:
                raise
            if fingerprint is not None and existing.fingerprint not in (None, fingerprint):
                raise IdempotencyConflict(existing) from None
            return existing, False

    def get(self, job_id: str) -> Job | None:
        row = self._one("SELECT * FROM jobs WHERE id = ?", (job_id,))
        return Job._from_row(row) if row else None

    def by_key(self, key: str) -> Job | None:
        row = self._one("SELECT * FROM jobs WHERE idempotency_key = ?", (key,))
        return Job._from_row(row) if row else None

    def list(self, limit: int = 20, offset: int = 0, status: str | None = None) -> tuple[list[Job], int]:
        """Jobs newest first, and the total count (of that status, if given)."""
        where, args = ("WHERE status = ?", (status,)) if status else ("", ())
        with self._lock:
            total = self._db.execute(f"SELECT COUNT(*) FROM jobs {where}", args).fetchone()[0]
            rows = self._db.execute(
                f"SELECT * FROM jobs {where} ORDER BY seq DESC LIMIT ? OFFSET ?", (*args, limit, offset)
            ).fetchall()
        return [Job._from_row(r) for r in rows], int(total)

    def counts(self) -> dict[str, int]:
        with self._lock:
            rows = self._db.execute("SELECT status, COUNT(*) FROM jobs GROUP BY status").fetchall()
        return {s: 0 for s in STATUSES} | {r[0]: int(r[1]) for r in rows}

    def mark_running(self, job_id: str) -> bool:
        """accepted -> running (attempts + 1); False if the job is no longer accepted."""
        return (
            self._exec(
                "UPDATE jobs SET status='running', stage='starting', progress=0, started=?, attempts=attempts+1 "
                "WHERE id=? AND status='accepted'",
                (now(), job_id),
            )
            == 1
        )

    def set_progress(self, job_id: str, progress: float, stage: str) -> None:
        self._exec(
            "UPDATE jobs SET progress=?, stage=? WHERE id=? AND status='running'",
            (round(float(progress), 2), stage, job_id),
        )

    def finish(self, job_id: str, status: str, error: str | None = None, result: dict | None = None) -> bool:
        """running|accepted -> successful|failed; False if the job was dismissed meanwhile."""
        assert status in ("successful", "failed")
        progress_sql = "100" if status == "successful" else "progress"
        return (
            self._exec(
                f"UPDATE jobs SET status=?, stage=?, progress={progress_sql}, finished=?, error=?, result=? "
                "WHERE id=? AND status IN ('accepted','running')",
                (
                    status,
                    "done" if status == "successful" else "failed",
                    now(),
                    error,
                    strict_json.dumps(result or {}),
                    job_id,
                ),
            )
            == 1
        )

    def requeue(self, job_id: str, reason: str) -> None:
        self._exec(
            "UPDATE jobs SET status='accepted', stage='queued', progress=0, error=? WHERE id=?", (reason, job_id)
        )

    def dismiss(self, job_id: str) -> bool:
        """Any non-dismissed job -> dismissed (its files are removed by the caller)."""
        return (
            self._exec(
                "UPDATE jobs SET status='dismissed', stage='dismissed', finished=COALESCE(finished, ?) "
                "WHERE id=? AND status != 'dismissed'",
                (now(), job_id),
            )
            == 1
        )

    def delete(self, job_id: str) -> None:
        """Forget a job that was never admitted (its key may be used again)."""
        self._exec("DELETE FROM jobs WHERE id=?", (job_id,))

    def recover(self, max_attempts: int) -> tuple[builtins.list[str], builtins.list[str]]:
        """After a crash or restart: jobs left running are queued again, or failed once they have
        used ``max_attempts`` runs. Returns (ids to run, in submission order; ids failed)."""
        failed = []
        with self._lock:
            rows = self._db.execute("SELECT id, attempts FROM jobs WHERE status='running'").fetchall()
        for row in rows:
            if row["attempts"] >= max_attempts:
                self._exec(
                    "UPDATE jobs SET status='failed', stage='failed', finished=?, error=? WHERE id=?",
                    (
                        now(),
                        f"interrupted {row['attempts']} time(s) by a server crash or restart; not retried",
                        row["id"],
                    ),
                )
                failed.append(row["id"])
            else:
                self.requeue(row["id"], "interrupted by a server crash or restart; run again")
        with self._lock:
            queued = [r[0] for r in self._db.execute("SELECT id FROM jobs WHERE status='accepted' ORDER BY seq")]
        return queued, failed
