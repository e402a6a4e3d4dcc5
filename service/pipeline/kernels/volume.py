"""The gather of row blocks onto the banded layout, compiled with numba: the same copies as
``service.pipeline.volume.blocks_cells`` (the reference), so the same cells bit for bit.

Blocks are (rows, K_b, W) disparity-major (``volume.RowBlock``); the banded layout is (H, W, K)
with cell k of pixel (y, x) at disparity ``offset[y, x] + k`` (pixels).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from service.pipeline.kernels import INVALID as INV
from service.pipeline.kernels import INVALID_THRESHOLD as THRESHOLD


@njit(cache=True, parallel=True, nogil=True)
def gather_block(  # pragma: no cover
    total: np.ndarray, r0: int, cells: np.ndarray, offset: np.ndarray, off: int
) -> None:
    """total[r0 + i, x, k] = cells[i, offset[r0 + i, x] - off + k, x] where that index lies in
    the block's band, else INVALID: one row block (band offset ``off``) onto the layout."""
    rows, kb, w = cells.shape
    band = total.shape[2]
    for i in prange(rows):
        y = r0 + i
        for x in range(w):
            s = offset[y, x] - off
            for k in range(band):
                j = s + k
                if j >= 0 and j < kb:
                    total[y, x, k] = cells[i, j, x]
                else:
                    total[y, x, k] = INV


def blocks_cells(parts: list[tuple[int, int, int, np.ndarray]], offset: np.ndarray, band: int) -> np.ndarray:
    """``volume.blocks_cells`` (its arguments) with the compiled gather."""
    total = np.empty((*offset.shape, band), np.float32)
    off = np.ascontiguousarray(offset, dtype=np.int32)
    covered = np.zeros(offset.shape[0], bool)
    for r0, r1, o, cells in parts:
        covered[r0:r1] = True
        gather_block(total, int(r0), np.ascontiguousarray(cells), off, int(o))
    total[~covered] = INV
    return total


@njit(cache=True, parallel=True, nogil=True)
def pixel_spans(cost: np.ndarray, first: np.ndarray, last: np.ndarray) -> None:  # pragma: no cover - compiled
    """Per pixel of a banded volume (n, W, K): its first and last candidate cell (cost below the
    threshold), -1 for both where it has none."""
    n, w, k = cost.shape
    for y in prange(n):
        for x in range(w):
            a = -1
            z = -1
            for j in range(k):
                if cost[y, x, j] < THRESHOLD:
                    if a < 0:
                        a = j
                    z = j
            first[y, x] = a
            last[y, x] = z


@njit(cache=True, parallel=True, nogil=True)
def fill_block(
    dense: np.ndarray, cost: np.ndarray, offset: np.ndarray, first: np.ndarray, r0: int, lo: int
) -> None:  # pragma: no cover - compiled
    """dense[i, m, x] = cost[r0 + i, x, m - (offset - lo)] for the pixels with a candidate
    (``first`` >= 0), where that cell lies in the pixel's band; every other cell INV
    (``volume._to_block``'s copies). Each block row is written whole, in order."""
    rows, kb, w = dense.shape
    k = cost.shape[2]
    for i in prange(rows):
        y = r0 + i
        shift = np.empty(w, np.int64)
        for x in range(w):
            # a pixel without candidates: a shift that puts every cell outside its band
            shift[x] = offset[y, x] - lo if first[y, x] >= 0 else kb + k
        for m in range(kb):
            out = dense[i, m]
            for x in range(w):
                j = m - shift[x]
                out[x] = cost[y, x, j] if 0 <= j < k else INV


def to_blocks(cost: np.ndarray, offset: np.ndarray, rows: int) -> list[tuple[int, int, int, np.ndarray]]:
    """``volume.to_blocks``' (r0, r1, offset, cells) with the compiled spans and copies."""
    c = np.ascontiguousarray(cost)
    off = np.ascontiguousarray(offset, dtype=np.int64)
    n, w, _ = c.shape
    first = np.empty((n, w), np.int64)
    last = np.empty((n, w), np.int64)
    pixel_spans(c, first, last)
    out = []
    for r0 in range(0, n, rows):
        r1 = min(n, r0 + rows)
        has = first[r0:r1] >= 0
        if not has.any():
            out.append((r0, r1, 0, np.full((r1 - r0, 1, w), INV, np.float32)))
            continue
        lo = int((off[r0:r1] + first[r0:r1])[has].min())
        kb = int((off[r0:r1] + last[r0:r1])[has].max()) + 1 - lo
        dense = np.empty((r1 - r0, kb, w), np.float32)
        fill_block(dense, c, off, first, r0, lo)
        out.append((r0, r1, lo, dense))
    return out
