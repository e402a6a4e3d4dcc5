"""What a level cut into row strips keeps between its passes (``SpillStore``): the states of SGM's
vertical paths, and the cost blocks its upward pass computed for the strips.

A level cut into row strips gives the SGM sums of one pass over it when each strip's vertical
paths enter with their state at the row beyond it (``sgm.PathState``). Those states are computed
ahead (an upward scan, strip by strip from the bottom, or a downward one from the top) and read
back once per strip that enters with them: they stay in memory up to a share of the strip
budget and wait in a temporary folder beyond it.
"""

from __future__ import annotations

import os
import shutil
import socket
import tempfile
from collections.abc import Hashable
from pathlib import Path

import numpy as np

from service.pipeline.sgm import PathState
from service.pipeline.volume import ROW_BLOCK, RowBlock

#: the share of the strip budget a store's states may hold in memory before they go to disk
SEAM_SHARE = 0.125
#: a store's temporary folder: this prefix, the host and the process, then tempfile's suffix
FOLDER_PREFIX = "deepsim-seams-"


def _folder_prefix() -> str:
    return f"{FOLDER_PREFIX}{socket.gethostname()}-{os.getpid()}-"


def remove_stale_folders(root: str | None = None) -> int:
    """Remove the stores' folders that processes of this host left in ``root`` (the temporary
    folder) when they died before closing them (killed, out of memory); returns how many. A
    folder of a process still running, or of another host sharing the folder, is left alone."""
    base = Path(root or tempfile.gettempdir())
    host = socket.gethostname()
    removed = 0
    for path in base.glob(f"{FOLDER_PREFIX}{host}-*-*"):
        parts = path.name[len(FOLDER_PREFIX) + len(host) + 1 :].split("-")
        if len(parts) != 2 or not parts[0].isdigit() or _alive(int(parts[0])):
            continue  # another host's name with a dash, or a live process
        shutil.rmtree(path, ignore_errors=True)
        removed += 1
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


class SpillStore:
    """Arrays kept between a level's passes, in memory up to a share of the budget and spilled to
    disk beyond it: path states by key (an image row, or a tuple naming the scan and the row), kept in
    memory while they take at most ``SEAM_SHARE`` of ``budget_bytes``, else written to a
    temporary folder (removed with the store) while it holds at most ``disk_bytes``; each is
    dropped after its last read. The matcher keeps a level's cost blocks in one too, as
    (costs, band offset) pairs by their first image row."""

    def __init__(self, budget_bytes: float, disk_bytes: float = float("inf")) -> None:
        self.budget = SEAM_SHARE * budget_bytes
        self.disk_budget = disk_bytes
        self.on_disk_bytes = 0
        self.held = 0
        self.memory: dict[Hashable, PathState] = {}
        self.folder: tempfile.TemporaryDirectory | None = None
        self.on_disk: dict[Hashable, tuple[Path, int]] = {}
        self.reads: dict[Hashable, int] = {}
        self.written = 0

    def __contains__(self, key: Hashable) -> bool:
        return key in self.reads

    def put(self, key: Hashable, state: PathState, reads: int = 1) -> bool:
        """Keep ``state`` under ``key`` for ``reads`` reads (``pop``); False, keeping nothing,
        when neither the memory share nor the disk allowance has room for it."""
        size = state.values.nbytes
        if self.held + size <= self.budget:
            self.reads[key] = reads
            self.memory[key] = state
            self.held += size
            return True
        if self.on_disk_bytes + size > self.disk_budget:
            return False
        self.reads[key] = reads
        self.on_disk_bytes += size
        if self.folder is None:
            self.folder = tempfile.TemporaryDirectory(prefix=_folder_prefix())
        path = Path(self.folder.name) / f"{self.written}.npy"
        self.written += 1
        np.save(path, state.values)
        self.on_disk[key] = (path, state.offset)
        return True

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
            self.on_disk_bytes -= state.values.nbytes
            path.unlink()
        return state

    def close(self) -> None:
        """Drop every state and the temporary folder."""
        self.memory.clear()
        self.on_disk.clear()
        self.reads.clear()
        self.held = self.on_disk_bytes = 0
        if self.folder is not None:
            self.folder.cleanup()
            self.folder = None


def keep_blocks(store: SpillStore, blocks: list[RowBlock], row0: int, key: Hashable = (), reads=lambda row: 1) -> None:
    """Put cost blocks (rows ``row0 + r0`` ..) in ``store``, each as (costs, band offset) under
    ``(key, its first row)`` for ``reads(first row)`` reads; those that find no room are left out
    (``kept_blocks`` then finds their rows missing)."""
    for b in blocks:
        store.put((key, row0 + b.r0), PathState(b.cost, b.offset), reads(row0 + b.r0))


def kept_blocks(
    store: SpillStore, rows: slice, key: Hashable = (), block_rows: int = ROW_BLOCK
) -> list[RowBlock] | None:
    """The cost blocks of image ``rows`` that ``keep_blocks`` put under ``key``, as blocks of
    rows relative to ``rows.start``; None when one is missing (the others are read all the
    same, so that they are freed)."""
    got = [(r, store.pop((key, r))) for r in range(rows.start, rows.stop, block_rows)]
    if any(state is None for _, state in got):
        return None
    return [
        RowBlock(r - rows.start, r - rows.start + st.values.shape[0], st.offset, st.values)
        for r, st in got
        if st is not None
    ]
