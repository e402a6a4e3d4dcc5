"""The batch ledger: an append-only JSON Lines file in the output folder recording, per row, the
Idempotency-Key used, the job id once known and the outcome. The last record of a row wins;
each record is flushed and fsynced, so a killed client loses at most the line being written."""

from __future__ import annotations

import datetime as _dt
import json
import os
import threading
from dataclasses import asdict, dataclass
from pathlib import Path

from service.core import strict_json

NAME = ".deepsim-batch.jsonl"


@dataclass
class Entry:
    row: str
    state: str  # submitting (key chosen, POST not answered), submitted, done, failed
    key: str
    generation: int = 0
    job: str | None = None
    reason: str | None = None
    time: str = ""


class Ledger:
    def __init__(self, out_dir: Path):
        self.path = Path(out_dir) / NAME
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self.entries: dict[str, Entry] = {}
        if self.path.is_file():
            for line in self.path.read_text().splitlines():
                try:
                    rec = json.loads(line)
                    self.entries[rec["row"]] = Entry(**rec)
                except (json.JSONDecodeError, KeyError, TypeError):
                    continue  # a torn last line from a killed run
        self._fh = open(self.path, "a", encoding="utf-8")

    def get(self, row: str) -> Entry | None:
        return self.entries.get(row)

    def record(self, entry: Entry) -> None:
        entry.time = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
        with self._lock:
            self.entries[entry.row] = entry
            self._fh.write(strict_json.dumps(asdict(entry)) + "\n")
            self._fh.flush()
            os.fsync(self._fh.fileno())

    def close(self) -> None:
        self._fh.close()
