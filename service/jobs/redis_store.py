"""Job state in Redis, for the celery backend: every API replica and worker sees the same jobs.

Same interface and status rules as the SQLite ``JobStore``. Keys (after the prefix):
``job:<id>`` (hash), ``jobs`` (sorted set by submission order), ``status:<status>`` (one sorted
set per status, for counts and filtered listing), ``key:<idempotency key>`` (job id), ``seq``.
Transitions are Lua scripts, so a status check and its change are one atomic step.
"""

from __future__ import annotations

import builtins
import json
import uuid

import redis

from service.core import strict_json
from service.jobs.store import STATUSES, IdempotencyConflict, Job, now

_CREATE = """
local prefix, id = ARGV[1], ARGV[2]
if KEYS[2] ~= '' then
  local existing = redis.call('GET', KEYS[2])
  if existing then return {0, existing} end
end
local seq = redis.call('INCR', prefix .. 'seq')
redis.call('HSET', KEYS[1], 'seq', seq)
for i = 3, #ARGV, 2 do redis.call('HSET', KEYS[1], ARGV[i], ARGV[i + 1]) end
redis.call('ZADD', prefix .. 'jobs', seq, id)
redis.call('ZADD', prefix .. 'status:accepted', seq, id)
if KEYS[2] ~= '' then redis.call('SET', KEYS[2], id) end
return {1, id}
"""

# KEYS[1] job hash; ARGV: prefix, allowed statuses "a,b", new status, then field/value pairs;
# a field named "+attempts" is incremented by its value.
_TRANSITION = """
local cur = redis.call('HGET', KEYS[1], 'status')
if not cur then return 0 end
local ok = false
for s in string.gmatch(ARGV[2], '[^,]+') do if s == cur then ok = true end end
if not ok then return 0 end
local id, seq = redis.call('HGET', KEYS[1], 'id'), redis.call('HGET', KEYS[1], 'seq')
if ARGV[3] ~= cur then
  redis.call('ZREM', ARGV[1] .. 'status:' .. cur, id)
  redis.call('ZADD', ARGV[1] .. 'status:' .. ARGV[3], seq, id)
  redis.call('HSET', KEYS[1], 'status', ARGV[3])
end
for i = 4, #ARGV, 2 do
  if ARGV[i] == '+attempts' then redis.call('HINCRBY', KEYS[1], 'attempts', ARGV[i + 1])
  else redis.call('HSET', KEYS[1], ARGV[i], ARGV[i + 1]) end
end
return 1
"""

_FIELDS = (
    "id",
    "status",
    "stage",
    "progress",
    "created",
    "started",
    "finished",
    "error",
    "attempts",
    "params",
    "idempotency_key",
    "fingerprint",
    "result",
)


def _enc(v) -> str:
    return "" if v is None else str(v)


class RedisJobStore:
    def __init__(self, url: str, prefix: str = "deepsim:"):
        self.r = redis.Redis.from_url(
            url, decode_responses=True, socket_timeout=10, socket_connect_timeout=5, health_check_interval=30
        )
        self.p = prefix
        self._create = self.r.register_script(_CREATE)
        self._transition = self.r.register_script(_TRANSITION)

    def _job_key(self, job_id: str) -> str:
        return f"{self.p}job:{job_id}"

    def close(self) -> None:
        self.r.close()

    def ping(self) -> bool:
        return bool(self.r.ping())

    def _move(self, job_id: str, allowed: tuple[str, ...], status: str, **fields) -> bool:
        args = [self.p, ",".join(allowed), status]
        for k, v in fields.items():
            args += ["+attempts" if k == "attempts_inc" else k, _enc(v)]
        return self._transition(keys=[self._job_key(job_id)], args=args) == 1

    @staticmethod
    def _from_hash(h: dict) -> Job:
        def opt(k):
            return h.get(k) or None

        return Job(
            id=h["id"],
            status=h["status"],
            params=json.loads(h.get("params") or "{}"),
            created=h["created"],
            stage=h.get("stage", "queued"),
            progress=float(h.get("progress") or 0),
            started=opt("started"),
            finished=opt("finished"),
            error=opt("error"),
            attempts=int(h.get("attempts") or 0),
            idempotency_key=opt("idempotency_key"),
            fingerprint=opt("fingerprint"),
            result=json.loads(h["result"]) if h.get("result") else {},
        )

    # -- the JobStore interface ---------------------------------------------
    def create(
        self,
        params: dict,
        idempotency_key: str | None = None,
        fingerprint: str | None = None,
        job_id: str | None = None,
    ) -> tuple[Job, bool]:
        job = Job(
            id=job_id or uuid.uuid4().hex,
            status="accepted",
            params=params,
            created=now(),
            idempotency_key=idempotency_key,
            fingerprint=fingerprint,
        )
        fields = {
            "id": job.id,
            "status": "accepted",
            "stage": "queued",
            "progress": 0,
            "created": job.created,
            "attempts": 0,
            "params": strict_json.dumps(params),
            "idempotency_key": _enc(idempotency_key),
            "fingerprint": _enc(fingerprint),
        }
        args = [self.p, job.id] + [x for kv in fields.items() for x in (kv[0], _enc(kv[1]))]
        key = f"{self.p}key:{idempotency_key}" if idempotency_key else ""
        created, jid = self._create(keys=[self._job_key(job.id), key], args=args)
        if created:
            return job, True
        existing = self.get(jid)
        if existing is None:
            raise RuntimeError(f"idempotency key {idempotency_key!r} points to a missing job {jid}")
        if fingerprint is not None and existing.fingerprint not in (None, fingerprint):
            raise IdempotencyConflict(existing)
        return existing, False

    def get(self, job_id: str) -> Job | None:
        h = self.r.hgetall(self._job_key(job_id))
        return self._from_hash(h) if h else None

    def by_key(self, key: str) -> Job | None:
        jid = self.r.get(f"{self.p}key:{key}")
        return self.get(str(jid)) if jid else None

    def list(self, limit: int = 20, offset: int = 0, status: str | None = None) -> tuple[list[Job], int]:
        zkey = f"{self.p}status:{status}" if status else f"{self.p}jobs"
        total = self.r.zcard(zkey)
        ids = self.r.zrevrange(zkey, offset, offset + limit - 1)
        pipe = self.r.pipeline()
        for jid in ids:
            pipe.hgetall(self._job_key(str(jid)))
        return [self._from_hash(h) for h in pipe.execute() if h], int(total)

    def counts(self) -> dict[str, int]:
        pipe = self.r.pipeline()
        for s in STATUSES:
            pipe.zcard(f"{self.p}status:{s}")
        return dict(zip(STATUSES, map(int, pipe.execute())))

    def mark_running(self, job_id: str) -> bool:
        return self._move(job_id, ("accepted",), "running", stage="starting", progress=0, started=now(), attempts_inc=1)

    def set_progress(self, job_id: str, progress: float, stage: str) -> None:
        self._move(job_id, ("running",), "running", progress=round(float(progress), 2), stage=stage)

    def finish(self, job_id: str, status: str, error: str | None = None, result: dict | None = None) -> bool:
        assert status in ("successful", "failed")
        fields: dict[str, object] = {
            "stage": "done" if status == "successful" else "failed",
            "finished": now(),
            "error": error,
            "result": strict_json.dumps(result or {}),
        }
        if status == "successful":
            fields["progress"] = 100
        return self._move(job_id, ("accepted", "running"), status, **fields)

    def requeue(self, job_id: str, reason: str) -> None:
        self._move(job_id, ("running", "accepted"), "accepted", stage="queued", progress=0, error=reason)

    def dismiss(self, job_id: str) -> bool:
        job = self.get(job_id)
        fields = {"stage": "dismissed"}
        if job is not None and not job.finished:
            fields["finished"] = now()
        return self._move(job_id, tuple(s for s in STATUSES if s != "dismissed"), "dismissed", **fields)

    def delete(self, job_id: str) -> None:
        job = self.get(job_id)
        pipe = self.r.pipeline()
        pipe.delete(self._job_key(job_id))
        pipe.zrem(f"{self.p}jobs", job_id)
        for s in STATUSES:
            pipe.zrem(f"{self.p}status:{s}", job_id)
        if job is not None and job.idempotency_key:
            pipe.delete(f"{self.p}key:{job.idempotency_key}")
        pipe.execute()

    def recover(self, max_attempts: int) -> tuple[builtins.list[str], builtins.list[str]]:
        """Nothing to do here: with Celery, late acknowledgement re-delivers interrupted jobs."""
        return [], []
