"""Winner-take-all with parabola sub-pixel refinement on SGM sums in row blocks, compiled with
numba: the same winner (the first smallest sum; a NaN wins, as ``np.argmin`` has it) and the same
float32 operations as ``service.pipeline.disparity`` (the reference), so the same disparities bit
for bit.

Blocks are (rows, K, W) disparity-major (``sgm.BlockSums``); cell k of a block at band offset
``offset`` is disparity ``offset + k`` (pixels).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from service.pipeline.kernels import INVALID_THRESHOLD as THRESHOLD


@njit(cache=True, parallel=True, nogil=True)
def winner_block(sums: np.ndarray, offset: int, disp: np.ndarray, has: np.ndarray) -> None:  # pragma: no cover
    """disp[i, x] = offset + the winner of sums[i, :, x] + the parabola's vertex (within half a
    pixel; none at the band's ends or beside a non-candidate), NaN without a candidate;
    has[i, x] = whether the winner is a candidate."""
    rows, k, w = sums.shape
    two = np.float32(2.0)
    tiny = np.float32(1e-12)
    half = np.float32(0.5)
    for i in prange(rows):
        for x in range(w):
            bi = 0
            bv = sums[i, 0, x]
            if not np.isnan(bv):
                for j in range(1, k):
                    v = sums[i, j, x]
                    if np.isnan(v):
                        bi = j
                        bv = v
                        break
                    if v < bv:
                        bv = v
                        bi = j
            ok = bv < THRESHOLD
            d = np.float32(offset + bi)
            if k >= 3:
                left = sums[i, max(bi - 1, 0), x]
                right = sums[i, min(bi + 1, k - 1), x]
                if bi > 0 and bi < k - 1 and left < THRESHOLD and right < THRESHOLD:
                    curv = (left - two * bv) + right
                    if curv > 0:
                        delta = (left - right) / (two * max(curv, tiny))
                        d = d + min(max(delta, -half), half)
            has[i, x] = ok
            disp[i, x] = d if ok else np.float32(np.nan)
