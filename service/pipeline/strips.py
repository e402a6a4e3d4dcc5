"""A level's row strips: their plan, their memory and margins, and the disk that keeps a level's
costs between its upward pass and its strips (``service.pipeline.level``)."""

from __future__ import annotations

import shutil
import tempfile

import numpy as np

from service.pipeline.config import MatchConfig
from service.pipeline.seams import SpillStore
from service.pipeline.volume import ROW_BLOCK

#: bytes per candidate cell of a strip (at its widest row-block band), both views together: each
#: view's row blocks of costs, SGM's sums, the horizontal paths' (W, K, rows) copies of costs and
#: sums (at most half the cells at a time), and their temporaries; fitted to peak RSS
#: (``python -m benchmarks.memory_large --calibrate``)
STRIP_BYTES_PER_CELL = 32
#: bytes per pixel of a strip besides its cells: disparities, masks, SGM's per-row work arrays
STRIP_BYTES_PER_PIXEL = 96
#: the fewest rows a strip has, whatever the budget
MIN_STRIP_ROWS = 16


def strip_bytes(rows: int, width: int, band: int, extra_per_pixel: int = 0, extra_per_cell: int = 0) -> int:
    """Memory of one strip of ``rows`` x ``width`` pixels and ``band`` candidates (bytes)."""
    return rows * width * (band * (STRIP_BYTES_PER_CELL + extra_per_cell) + STRIP_BYTES_PER_PIXEL + extra_per_pixel)


def margin_rows(config: MatchConfig) -> int:
    """Rows computed above and below a strip's own (``MatchConfig.strip_margin``): at least the
    final filter's radius."""
    return max(config.strip_margin, config.wm_radius if config.weighted_median else config.median_size // 2)


#: upward SGM paths whose state a strip's lower edge keeps (8 paths: three upward; 4: one), each
#: (K, W) float32 per view: ``upward_states`` holds them for the whole level
UPWARD_PATHS = {8: 3, 4: 1}


def seam_bytes(strips: int, width: int, band: int, directions: int = 8) -> int:
    """Memory of the upward paths' states a level of ``strips`` row strips holds (both views)."""
    return 2 * max(0, strips - 1) * UPWARD_PATHS[directions] * band * width * 4


def plan_strips(
    row_band: np.ndarray, width: int, budget_mb: float, margin: int, extra_per_pixel: int = 0, extra_per_cell: int = 0
) -> list[tuple[int, int, int, int]]:
    """Row strips (r0, r1, e0, e1) of a level: the core rows [r0, r1) and the rows computed
    with their margins [e0, e1). Each strip is sized from the widest band of its own rows
    (``row_band``, per image row: its row block's band), so a wide interval costs its own rows
    only; the whole level is one strip, without margins, when it fits ``budget_mb``. Strips and
    margins start on whole row blocks (``volume.ROW_BLOCK``), so that a strip's blocks are the
    level's."""
    h = len(row_band)
    budget = budget_mb * 2**20
    if strip_bytes(h, width, int(row_band.max()), extra_per_pixel, extra_per_cell) <= budget:
        return [(0, h, 0, h)]
    margin = ROW_BLOCK * -(-margin // ROW_BLOCK)
    strips = []
    r0 = 0
    while r0 < h:
        e0 = max(0, r0 - margin)
        ends = np.minimum(h, np.arange(r0 + 1, h + 1) + margin)  # e1 for r1 = r0 + 1 .. h
        bands = np.maximum.accumulate(row_band[e0:])[ends - e0 - 1]
        cost = (
            (ends - e0)
            * width
            * (bands * (STRIP_BYTES_PER_CELL + extra_per_cell) + STRIP_BYTES_PER_PIXEL + extra_per_pixel)
        )
        fits = np.flatnonzero(cost <= budget)
        n = max(MIN_STRIP_ROWS, int(fits[-1]) + 1 if fits.size else 0)
        r1 = min(h, r0 + max(ROW_BLOCK, n // ROW_BLOCK * ROW_BLOCK))
        strips.append((r0, r1, e0, min(h, r1 + margin)))
        r0 = r1
    return strips


def cache_disk_bytes(config: MatchConfig) -> float:
    """One view's disk allowance for a level's kept costs: half of ``cost_cache_mb`` and of the
    temporary folder's free space."""
    try:
        free = shutil.disk_usage(tempfile.gettempdir()).free
    except OSError:
        free = 0
    return min(config.cost_cache_mb * 2**20, free / 2) / 2


def cost_cache(config: MatchConfig) -> SpillStore:
    """One view's store of a level's cost blocks between the upward pass and the strips: on
    disk (none held in memory: the budget is the strips'), within ``cache_disk_bytes``."""
    return SpillStore(0, cache_disk_bytes(config))
