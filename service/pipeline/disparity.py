"""Winner-take-all disparity and parabola sub-pixel refinement.

All disparities follow left (x, y) <-> right (x - d, y).
"""

from __future__ import annotations

import numpy as np

from service.pipeline.volume import INVALID_THRESHOLD


def winner_take_all(aggregated: np.ndarray, offset: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(disparity float32 with parabola refinement, band index int32, has-candidate bool), (H, W).

    Pixels without any candidate get NaN.
    """
    h, w, k = aggregated.shape
    idx = np.argmin(aggregated, axis=2).astype(np.int32)
    best = np.take_along_axis(aggregated, idx[:, :, None], axis=2)[:, :, 0]
    has = best < INVALID_THRESHOLD
    disp = (offset + idx).astype(np.float32)
    if k >= 3:
        left = np.take_along_axis(aggregated, np.maximum(idx - 1, 0)[:, :, None], axis=2)[:, :, 0]
        right = np.take_along_axis(aggregated, np.minimum(idx + 1, k - 1)[:, :, None], axis=2)[:, :, 0]
        inner = (idx > 0) & (idx < k - 1) & (left < INVALID_THRESHOLD) & (right < INVALID_THRESHOLD)
        curv = np.where(inner, left - 2 * best + right, 1.0).astype(np.float32)
        delta = np.where(inner & (curv > 0), (left - right) / (2 * np.maximum(curv, 1e-12)), 0.0)
        disp += np.clip(delta, -0.5, 0.5).astype(np.float32)
    disp[~has] = np.nan
    return disp, idx, has
