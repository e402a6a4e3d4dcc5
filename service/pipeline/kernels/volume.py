"""The gather of row blocks onto the banded layout, compiled with numba: the same copies as
``service.pipeline.volume.blocks_cells`` (the reference), so the same cells bit for bit.

Blocks are (rows, K_b, W) disparity-major (``volume.RowBlock``); the banded layout is (H, W, K)
with cell k of pixel (y, x) at disparity ``offset[y, x] + k`` (pixels).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

INV = np.float32(1e30)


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
