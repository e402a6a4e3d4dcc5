"""Run a manifest against a service: bounded concurrency, idempotent submission, polling,
atomic downloads with a sidecar per row, a ledger that makes a rerun resume."""

from __future__ import annotations

import concurrent.futures as cf
import hashlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

from service.client.http import ServiceClient
from service.client.ledger import Entry, Ledger
from service.client.manifest import Row
from service.client.outcome import Outcome, Summary
from service.client.report import Reporter
from service.core import strict_json

RESULTS = ("disparity.tif", "similarity.tif", "occlusion.tif", "metadata.json", "preview.png")
SIDECAR = "job.json"


@dataclass
class Options:
    url: str
    out: Path
    concurrency: int = 4
    api_key: str | None = None
    force: bool = False
    #: send paths relative to this local folder (the server's DEEPSIM_INPUT_ROOT) instead of uploads
    server_root: Path | None = None
    poll_max_s: float = 5.0
    job_timeout_s: float = 24 * 3600.0


def _key_base(row: Row) -> str:
    """Stable per row content: a rerun of an unanswered POST reuses the key."""
    h = hashlib.sha256()
    for name, path in sorted(row.files().items()):
        st = path.stat()
        h.update(f"{name}={path}:{st.st_size}:{st.st_mtime_ns};".encode())
    h.update(json.dumps(row.form(), sort_keys=True).encode())
    return f"batch-{row.id}-{h.hexdigest()[:16]}"


def _finished(out: Path) -> bool:
    return all((out / name).is_file() for name in (*RESULTS, SIDECAR))


class BatchRunner:
    def __init__(self, options: Options, reporter: Reporter):
        self.o, self.report = options, reporter
        self.client = ServiceClient(options.url, options.api_key)
        self.ledger = Ledger(options.out)

    def close(self) -> None:
        self.client.close()
        self.ledger.close()

    def run(self, rows: list[Row]) -> Summary:
        t0 = time.monotonic()
        summary = Summary()
        self.report.start(len(rows))
        with cf.ThreadPoolExecutor(max(1, self.o.concurrency), thread_name_prefix="deepsim-batch") as ex:
            futures = {ex.submit(self._row, row): row for row in rows}
            for fut in cf.as_completed(futures):
                row = futures[fut]
                try:
                    outcome = fut.result()
                except Exception as exc:  # anything unexpected: this row failed, the others go on
                    outcome = Outcome(row.id, "failed", reason=f"{type(exc).__name__}: {exc}")
                    entry = self.ledger.get(row.id)
                    if entry is not None and entry.state != "submitted":
                        self.ledger.record(
                            Entry(row.id, "failed", entry.key, entry.generation, entry.job, outcome.reason)
                        )
                summary.outcomes.append(outcome)
                self.report.finished(outcome)
        summary.seconds = time.monotonic() - t0
        summary.retries = self.client.retries
        self.report.summary(summary)
        return summary

    # -- one row ------------------------------------------------------------
    def _row(self, row: Row) -> Outcome:
        t0 = time.monotonic()
        out = self.o.out / row.output
        entry = self.ledger.get(row.id)
        if entry is not None and entry.state == "done" and _finished(out) and not self.o.force:
            return Outcome(row.id, "skipped", entry.job, "finished in an earlier run")
        if entry is None or self.o.force or entry.state in ("failed", "done"):
            generation = 0 if entry is None else entry.generation + 1
            entry = Entry(row.id, "submitting", f"{_key_base(row)}-{generation}", generation)
            self.ledger.record(entry)
        if entry.state == "submitting" or entry.job is None:
            job = self._submit(row, entry.key)
            if isinstance(job, Outcome):
                self.ledger.record(Entry(row.id, "failed", entry.key, entry.generation, None, job.reason))
                return job
            entry = Entry(row.id, "submitted", entry.key, entry.generation, job)
            self.ledger.record(entry)
            self.report.event(row.id, "submitted", job=job)
        else:
            self.report.event(row.id, "resumed", job=entry.job)
        status = self._poll(row, entry.job)  # type: ignore[arg-type]
        if status["status"] != "successful":
            reason = status.get("error") or f"job {status['status']}"
            self.ledger.record(Entry(row.id, "failed", entry.key, entry.generation, entry.job, reason))
            return Outcome(row.id, "failed", entry.job, reason, time.monotonic() - t0)
        self._download(entry.job, out, row)  # type: ignore[arg-type]
        self.ledger.record(Entry(row.id, "done", entry.key, entry.generation, entry.job))
        return Outcome(row.id, "done", entry.job, None, time.monotonic() - t0)

    def _submit(self, row: Row, key: str) -> str | Outcome:
        data = row.form()
        files_factory = None
        if self.o.server_root is not None:
            root = self.o.server_root.resolve()
            for name, path in row.files().items():
                try:
                    data[f"{name}_path"] = str(path.relative_to(root))
                except ValueError:
                    return Outcome(row.id, "failed", reason=f"{name} {path} is not under --server-root {root}")
        else:

            def files_factory():
                return {name: (path.name, open(path, "rb")) for name, path in row.files().items()}

        r = self.client.request("POST", "/v1/jobs", files=files_factory, data=data, headers={"Idempotency-Key": key})
        if r.status_code in (200, 202):
            return r.json()["id"]
        return Outcome(row.id, "failed", reason=_problem(r))

    def _poll(self, row: Row, job: str) -> dict:
        delay, deadline, last = 0.2, time.monotonic() + self.o.job_timeout_s, None
        while True:
            r = self.client.request("GET", f"/v1/jobs/{job}")
            if r.status_code == 404:
                return {
                    "status": "failed",
                    "error": f"job {job} is unknown to the server (its data was lost?); "
                    "rerun with --force to submit again",
                }
            if r.status_code != 200:
                return {"status": "failed", "error": _problem(r)}
            body = r.json()
            if body["status"] in ("successful", "failed", "dismissed"):
                return body
            if (body["status"], body["progress"]) != last:
                last = (body["status"], body["progress"])
                self.report.event(row.id, body["status"], job=job, progress=body["progress"], stage=body["stage"])
            if time.monotonic() > deadline:
                return {"status": "failed", "error": f"still {body['status']} after {self.o.job_timeout_s:.0f} s"}
            time.sleep(delay)
            delay = min(self.o.poll_max_s, delay * 1.5)

    def _download(self, job: str, out: Path, row: Row) -> None:
        out.mkdir(parents=True, exist_ok=True)
        for name in RESULTS:
            final, part = out / name, out / f"{name}.part"
            with open(part, "ab") as fh:  # an earlier interrupted download resumes (Range)
                r = self.client.stream_to(f"/v1/jobs/{job}/results/{name}", fh)
                if r.status_code not in (200, 206):
                    raise RuntimeError(f"download of {name}: {_problem(r)}")
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(part, final)
        meta = json.loads((out / "metadata.json").read_text())
        sidecar = {
            "row": row.id,
            "job": job,
            "url": f"{self.o.url.rstrip('/')}/v1/jobs/{job}",
            "model": meta.get("model", {}),
            # typed as the request schema holds them (numbers as numbers), not as the form's strings
            "parameters": {
                **row.params.model_dump(mode="json", exclude_none=True, exclude_defaults=True),
                "disparity_range": meta.get("disparity_range"),
            },
            "inputs": {k: str(v) for k, v in row.files().items()},
            "deepsim_version": meta.get("deepsim_version"),
        }
        tmp = out / f".{SIDECAR}.part"
        tmp.write_text(strict_json.dumps(sidecar, indent=2) + "\n")
        os.replace(tmp, out / SIDECAR)


def _problem(r) -> str:
    try:
        body = r.json()
        return f"HTTP {r.status_code}: {body.get('detail') or body}"
    except ValueError:
        return f"HTTP {r.status_code}: {r.text[:200]}"
