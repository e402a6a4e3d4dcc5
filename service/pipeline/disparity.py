"""Winner-take-all disparity, parabola sub-pixel refinement, right-view disparity.

All disparities follow left (x, y) <-> right (x - d, y).
"""

from __future__ import annotations

import numpy as np

from service.pipeline.volume import INVALID, INVALID_THRESHOLD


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


def right_disparity(aggregated: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """Integer right-view disparity from the left volume (OpenCV's disp2), float32, NaN if none.

    For right pixel xr the candidates are the cells (xr + d, d) of the left volume; the one
    with the lowest aggregated cost wins.
    """
    h, w, k = aggregated.shape
    best = np.full((h, w), INVALID, np.float32)
    out = np.full((h, w), np.nan, np.float32)
    d_lo, d_hi = int(offset.min()), int(offset.max()) + k - 1
    idx = np.empty((h, w), np.int32)
    for d in range(d_lo, d_hi + 1):
        x0, x1 = max(0, d), min(w, w + d)
        if x0 >= x1:
            continue
        np.subtract(d, offset[:, x0:x1], out=idx[:, x0:x1])
        sub = idx[:, x0:x1]
        inband = (sub >= 0) & (sub < k)
        if not inband.any():
            continue
        vals = np.take_along_axis(aggregated[:, x0:x1], np.clip(sub, 0, k - 1)[:, :, None], axis=2)[:, :, 0]
        vals[~inband] = INVALID
        tgt = best[:, x0 - d : x1 - d]
        better = vals < tgt
        tgt[better] = vals[better]
        out[:, x0 - d : x1 - d][better] = d
    return out
