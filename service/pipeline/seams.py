"""States of SGM's vertical paths held between row strips (``SeamStore``).

A level cut into row strips gives the SGM sums of one pass over it when each strip's vertical
paths enter with their state at the row beyond it (``sgm.PathState``). Those states are computed
ahead (an upward scan, strip by strip from the bottom, or a downward one from the top) and read
back once per strip that enters with them: they stay in memory up to a share of the strip
budget and wait in a temporary folder beyond it.
"""

from __future__ import annotations

import tempfile
from collections.abc import Hashable
from pathlib import Path

import numpy as np

from service.pipeline.sgm import PathState

#: the share of the strip budget a store's states may hold in memory before they go to disk
SEAM_SHARE = 0.125


class SeamStore:
    """Path states by key (an image row, or a tuple naming the scan and the row), kept in
    memory while they take at most ``SEAM_SHARE`` of ``budget_bytes``, else written to a
    temporary folder (removed with the store); each is dropped after its last read."""

    def __init__(self, budget_bytes: float) -> None:
        self.budget = SEAM_SHARE * budget_bytes
        self.held = 0
        self.memory: dict[Hashable, PathState] = {}
        self.folder: tempfile.TemporaryDirectory | None = None
        self.on_disk: dict[Hashable, tuple[Path, int]] = {}
        self.reads: dict[Hashable, int] = {}
        self.written = 0

    def __contains__(self, key: Hashable) -> bool:
        return key in self.reads

    def put(self, key: Hashable, state: PathState, reads: int = 1) -> None:
        """Keep ``state`` under ``key`` for ``reads`` reads (``pop``)."""
        self.reads[key] = reads
        size = state.values.nbytes
        if self.held + size <= self.budget:
            self.memory[key] = state
            self.held += size
            return
        if self.folder is None:
            self.folder = tempfile.TemporaryDirectory(prefix="deepsim-seams-")
        path = Path(self.folder.name) / f"{self.written}.npy"
        self.written += 1
        np.save(path, state.values)
        self.on_disk[key] = (path, state.offset)

    def pop(self, key: Hashable) -> PathState | None:
        """The state under ``key`` (None when there is none); freed at its last read."""
        if key not in self.reads:
            return None
        self.reads[key] -= 1
        last = self.reads[key] <= 0
        if last:
            del self.reads[key]
        if key in self.memory:
            state = self.memory[key]
            if last:
                del self.memory[key]
                self.held -= state.values.nbytes
            return state
        path, offset = self.on_disk[key]
        state = PathState(np.load(path), offset)
        if last:
            del self.on_disk[key]
            path.unlink()
        return state

    def close(self) -> None:
        """Drop every state and the temporary folder."""
        self.memory.clear()
        self.on_disk.clear()
        self.reads.clear()
        self.held = 0
        if self.folder is not None:
            self.folder.cleanup()
            self.folder = None
