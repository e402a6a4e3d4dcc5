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


@njit(cache=True, nogil=True)
def block_span(cost: np.ndarray, offset: np.ndarray, r0: int, r1: int) -> tuple[int, int, bool]:  # pragma: no cover
    """(band offset, band, any candidate) of the rows [r0, r1) of a banded volume: from the
    first to one past the last candidate cell (cost below the threshold) of any pixel."""
    n, w, k = cost.shape
    lo = 0
    hi = 0
    found = False
    for y in range(r0, r1):
        for x in range(w):
            first = -1
            last = -1
            for j in range(k):
                if cost[y, x, j] < THRESHOLD:
                    if first < 0:
                        first = j
                    last = j
            if first >= 0:
                a = offset[y, x] + first
                b = offset[y, x] + last + 1
                if not found:
                    lo, hi, found = a, b, True
                else:
                    lo = min(lo, a)
                    hi = max(hi, b)
    return lo, hi - lo, found


@njit(cache=True, parallel=True, nogil=True)
def fill_block(dense: np.ndarray, cost: np.ndarray, offset: np.ndarray, r0: int, lo: int) -> None:  # pragma: no cover
    """dense[i, m, x] = cost[r0 + i, x, m - (offset - lo)] for the pixels with a candidate, where
    that cell lies in the pixel's band; every other cell INV (``volume._to_block``'s copies)."""
    rows, kb, w = dense.shape
    k = cost.shape[2]
    for i in prange(rows):
        y = r0 + i
        for m in range(kb):
            for x in range(w):
                dense[i, m, x] = INV
        for x in range(w):
            has = False
            for j in range(k):
                if cost[y, x, j] < THRESHOLD:
                    has = True
                    break
            if not has:
                continue
            shift = offset[y, x] - lo
            for j in range(k):
                m = j + shift
                if m >= 0 and m < kb:
                    dense[i, m, x] = cost[y, x, j]


def to_blocks(cost: np.ndarray, offset: np.ndarray, rows: int) -> list[tuple[int, int, int, np.ndarray]]:
    """``volume.to_blocks``' (r0, r1, offset, cells) with the compiled span and copies."""
    c = np.ascontiguousarray(cost)
    off = np.ascontiguousarray(offset, dtype=np.int64)
    n, w, _ = c.shape
    out = []
    for r0 in range(0, n, rows):
        r1 = min(n, r0 + rows)
        lo, kb, found = block_span(c, off, r0, r1)
        if not found:
            out.append((r0, r1, 0, np.full((r1 - r0, 1, w), INV, np.float32)))
            continue
        dense = np.empty((r1 - r0, kb, w), np.float32)
        fill_block(dense, c, off, r0, lo)
        out.append((r0, r1, int(lo), dense))
    return out
