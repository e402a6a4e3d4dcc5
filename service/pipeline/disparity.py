"""Winner-take-all disparity and parabola sub-pixel refinement.

All disparities follow left (x, y) <-> right (x - d, y).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from service.pipeline.kernels import compiled
from service.pipeline.volume import INVALID_THRESHOLD

if TYPE_CHECKING:
    from service.pipeline.sgm import BlockSums


def winner_take_all(aggregated: np.ndarray, offset: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(disparity float32 with parabola refinement, band index int32, has-candidate bool), (H, W).

    Pixels without any candidate get NaN.
    """
    return _winner(aggregated, offset, axis=2)


def winner_take_all_blocks(
    blocks: list[BlockSums], shape: tuple[int, int], kernels: str | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(disparity, has-candidate) (H, W) of SGM sums in row blocks (``sgm.aggregate_blocks``),
    the same as ``winner_take_all`` on the whole volume. ``kernels``: numpy (here, the reference)
    or numba (``kernels.disparity``: the same maps)."""
    disp = np.empty(shape, np.float32)
    has = np.empty(shape, bool)
    if compiled(kernels):
        from service.pipeline.kernels.disparity import winner_block

        for b in blocks:
            winner_block(np.ascontiguousarray(b.sums), int(b.offset), disp[b.r0 : b.r1], has[b.r0 : b.r1])
        return disp, has
    for b in blocks:
        disp[b.r0 : b.r1], _, has[b.r0 : b.r1] = _winner(b.sums, np.int32(b.offset), axis=1)
    return disp, has


def _winner(aggregated: np.ndarray, offset, axis: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Winner-take-all along the candidates' ``axis`` (2: (H, W, K); 1: (H, K, W))."""
    k = aggregated.shape[axis]
    idx = np.argmin(aggregated, axis=axis).astype(np.int32)

    def at(i: np.ndarray) -> np.ndarray:
        return np.take_along_axis(aggregated, np.expand_dims(i, axis), axis=axis).squeeze(axis)

    best = at(idx)
    has = best < INVALID_THRESHOLD
    disp = (offset + idx).astype(np.float32)
    if k >= 3:
        left = at(np.maximum(idx - 1, 0))
        right = at(np.minimum(idx + 1, k - 1))
        inner = (idx > 0) & (idx < k - 1) & (left < INVALID_THRESHOLD) & (right < INVALID_THRESHOLD)
        curv = np.where(inner, left - 2 * best + right, 1.0).astype(np.float32)
        delta = np.where(inner & (curv > 0), (left - right) / (2 * np.maximum(curv, 1e-12)), 0.0)
        disp += np.clip(delta, -0.5, 0.5).astype(np.float32)
    disp[~has] = np.nan
    return disp, idx, has
