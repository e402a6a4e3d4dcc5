"""The fused cost's per-pixel statistics compiled with numba: the same cells, comparisons and
float32 subtractions as ``service.pipeline.matching_cost.fusion.inputs.pixel_stats`` (the reference).

Volumes are (n, W, K) float32 on one banded layout; a cell is a candidate where every cost is
below ``INVALID_THRESHOLD``.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from service.pipeline.kernels import INVALID_THRESHOLD as THRESHOLD


@njit(cache=True, parallel=True, nogil=True)
def and_candidates(cost: np.ndarray, valid: np.ndarray, width: np.ndarray, first: bool) -> None:  # pragma: no cover
    """valid &= cost < INVALID_THRESHOLD (``first``: valid = that), then (``first``) every cell
    beyond each pixel's ``width`` first cells no candidate. The comparison runs over a whole
    row's cells at once, each pixel's band included (one long loop LLVM vectorises, where a
    pixel's interval alone is too short for its vector loop: ``docs/kernels.md``); flat arrays
    on unsigned indices."""
    n, w, k = cost.shape
    c = cost.reshape(n * w * k)
    v = valid.reshape(n * w * k)
    for y in prange(n):
        row = np.uint64(y * w * k)
        if first:
            for j in range(np.uint64(w * k)):
                v[row + j] = c[row + j] < THRESHOLD
            for x in range(w):
                at = np.uint64((y * w + x) * k)
                for j in range(np.uint64(min(max(width[y, x], 0), k)), np.uint64(k)):
                    v[at + j] = False
        else:
            for j in range(np.uint64(w * k)):
                v[row + j] = v[row + j] & (c[row + j] < THRESHOLD)


@njit(cache=True, parallel=True, nogil=True)
def best_and_margin(
    cost: np.ndarray, valid: np.ndarray, width: np.ndarray, best: np.ndarray, kbest: np.ndarray, margin: np.ndarray
) -> None:  # pragma: no cover - compiled
    """Per pixel over its candidates: the best cost (0 where none), its first band index (0
    where none) and the margin to the best candidate at least two cells from it (1 where there
    is none): ``inputs._best_and_margin`` on the masked volume. The running best is a select,
    not a branch (which the cells' order would mispredict half the time)."""
    n, w, k = cost.shape
    inf = np.float32(np.inf)
    c = cost.reshape(n * w * k)
    v = valid.reshape(n * w * k)
    for y in prange(n):
        for x in range(w):
            bv = inf
            bi = 0
            m = min(width[y, x], k)  # no candidate beyond a pixel's interval
            at = np.uint64((y * w + x) * k)
            for j in range(m):
                cj = c[at + np.uint64(j)]
                take = v[at + np.uint64(j)] & (cj < bv)
                bv = cj if take else bv
                bi = j if take else bi
            second = inf
            for j in range(m):
                cj = c[at + np.uint64(j)]
                far = (j < bi - 1) | (j > bi + 1)
                take = v[at + np.uint64(j)] & far & (cj < second)
                second = cj if take else second
            kbest[y, x] = bi
            if bv < inf:
                best[y, x] = bv
                margin[y, x] = second - bv if second < inf else np.float32(1.0)
            else:
                best[y, x] = np.float32(0.0)
                margin[y, x] = np.float32(1.0)


def pixel_candidates(costs: list[np.ndarray], width: np.ndarray) -> np.ndarray:
    """The candidate mask (n, W, K) of volumes sharing one layout, whose pixels have no candidate
    beyond their ``width`` first cells (n, W)."""
    valid = np.empty(costs[0].shape, bool)
    for i, c in enumerate(costs):
        and_candidates(np.ascontiguousarray(c), valid, width, i == 0)
    return valid


def best_margins(cost: np.ndarray, valid: np.ndarray, width: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(best, band index of the best, margin), (n, W) each, of one volume over ``valid``."""
    n, w, _ = cost.shape
    best = np.empty((n, w), np.float32)
    kbest = np.empty((n, w), np.int64)
    margin = np.empty((n, w), np.float32)
    best_and_margin(np.ascontiguousarray(cost), valid, width, best, kbest, margin)
    return best, kbest, margin
