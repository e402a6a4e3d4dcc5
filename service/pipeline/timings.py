"""Seconds per stage of a match, from one helper: ``with timings.stage("sgm"): ...`` adds the
block's wall time to its stage. The matcher's ``MatchResult.timings`` (metadata.json's
``timings_s``, and the ``deepsim_stage_duration_seconds`` metric made from it) is one."""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager


class Timings(defaultdict[str, float]):
    """Seconds per stage name (0 for a stage not run yet)."""

    def __init__(self) -> None:
        super().__init__(float)

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Add the wall time of the ``with`` block to ``name``."""
        t = time.perf_counter()
        try:
            yield
        finally:
            self[name] += time.perf_counter() - t

    def add(self, other: Timings) -> None:
        """Add ``other``'s seconds to these and empty it (a view's own, after a strip)."""
        for key, v in other.items():
            self[key] += v
        other.clear()
