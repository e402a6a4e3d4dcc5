"""Progress of a batch: a rich progress bar on a terminal, plain lines or JSON lines otherwise."""

from __future__ import annotations

import sys
import threading
import time
from typing import TYPE_CHECKING

from service.client.outcome import Outcome, Summary
from service.core import strict_json

if TYPE_CHECKING:
    from rich.progress import TaskID


class Reporter:
    """Plain text, one line per event (for logs and pipes)."""

    def __init__(self, stream=None):
        self.stream = stream or sys.stderr
        self._lock = threading.Lock()
        self.total = 0

    def _line(self, text: str) -> None:
        with self._lock:
            self.stream.write(text + "\n")
            self.stream.flush()

    def start(self, total: int) -> None:
        self.total = total
        self._line(f"batch: {total} row(s)")

    def event(self, row: str, what: str, **info) -> None:
        extra = " ".join(f"{k}={v}" for k, v in info.items() if v is not None)
        self._line(f"{row}: {what} {extra}".rstrip())

    def finished(self, outcome: Outcome) -> None:
        self._line(f"{outcome.row}: {outcome.status}" + (f" ({outcome.reason})" if outcome.reason else ""))

    def summary(self, s: Summary) -> None:
        self._line(
            f"done {s.count('done')}, skipped {s.count('skipped')}, failed {s.count('failed')} "
            f"in {s.seconds:.1f} s ({s.retries} retried call(s))"
        )
        for o in s.failed:
            self._line(f"  FAILED {o.row}: {o.reason}")


class JsonReporter(Reporter):
    """One JSON object per line on stdout."""

    def __init__(self, stream=None):
        super().__init__(stream or sys.stdout)

    def _emit(self, **obj) -> None:
        obj["time"] = round(time.time(), 3)
        self._line(strict_json.dumps(obj))

    def start(self, total: int) -> None:
        self._emit(event="start", rows=total)

    def event(self, row: str, what: str, **info) -> None:
        self._emit(event=what, row=row, **{k: v for k, v in info.items() if v is not None})

    def finished(self, outcome: Outcome) -> None:
        self._emit(
            event="finished",
            row=outcome.row,
            status=outcome.status,
            job=outcome.job,
            reason=outcome.reason,
            seconds=round(outcome.seconds, 3),
        )

    def summary(self, s: Summary) -> None:
        self._emit(
            event="summary",
            done=s.count("done"),
            skipped=s.count("skipped"),
            failed=s.count("failed"),
            seconds=round(s.seconds, 3),
            retries=s.retries,
            failures=[{"row": o.row, "reason": o.reason} for o in s.failed],
        )


class RichReporter(Reporter):
    """A progress bar on a terminal."""

    def __init__(self):
        super().__init__()
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self.console = Console(stderr=True)
        self.progress = Progress(
            TextColumn("[bold]batch"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TextColumn("{task.fields[note]}"),
            console=self.console,
        )
        self.task: TaskID | None = None

    def start(self, total: int) -> None:
        self.total = total
        self.progress.start()
        self.task = self.progress.add_task("batch", total=total, note="")

    def event(self, row: str, what: str, **info) -> None:
        note = f"{row}: {what}" + (f" {info['progress']:.0f}%" if info.get("progress") is not None else "")
        if self.task is not None:
            self.progress.update(self.task, note=note)

    def finished(self, outcome: Outcome) -> None:
        if self.task is not None:
            self.progress.advance(self.task)
        if outcome.status == "failed":
            self.progress.console.print(f"[red]{outcome.row}: failed[/red] ({outcome.reason})")

    def summary(self, s: Summary) -> None:
        self.progress.stop()
        super().summary(s)


def choose(json_lines: bool) -> Reporter:
    if json_lines:
        return JsonReporter()
    if sys.stderr.isatty():
        return RichReporter()
    return Reporter()
