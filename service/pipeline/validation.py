"""Left-right consistency, occlusion and the filling of pixels that no right pixel matches."""

from __future__ import annotations

import numpy as np


def left_right_check(
    disp_left: np.ndarray, disp_right: np.ndarray, threshold: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """(occluded, mismatched) boolean (H, W) from the left and right disparities.

    A left pixel fails when its right match x - d has no disparity or one that differs by
    more than ``threshold``. After Hirschmueller (2008), a failure is an occlusion when the
    right pixel is claimed by a nearer surface (its disparity is larger than the left one,
    or it is outside the image) and a mismatch otherwise. NaN left pixels are neither.
    """
    h, w = disp_left.shape
    have = np.isfinite(disp_left)
    xr = np.rint(np.arange(w, dtype=np.float32)[None, :] - np.where(have, disp_left, 0)).astype(np.int64)
    inside = have & (xr >= 0) & (xr < w)
    rows = np.broadcast_to(np.arange(h)[:, None], (h, w))
    dr = np.full((h, w), np.nan, np.float32)
    dr[inside] = disp_right[rows[inside], xr[inside]]
    agree = inside & (np.abs(dr - disp_left) <= threshold)
    fail = have & ~agree
    occluded = fail & (~inside | ~np.isfinite(dr) | (dr > disp_left))
    mismatched = fail & ~occluded
    return occluded, mismatched


def fill_occlusions(disp: np.ndarray, holes: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Fill ``holes`` along each row with the farther (smaller) of the nearest kept disparities
    to the left and to the right (the background side, Hirschmueller 2008).

    ``valid`` marks pixels that must end with a value (the input's valid pixels); rows
    with no kept value at all are left as they are.
    """
    keep = np.isfinite(disp) & ~holes
    h, w = disp.shape
    cols = np.arange(w)
    idx_l = np.where(keep, cols[None, :], -1)
    np.maximum.accumulate(idx_l, axis=1, out=idx_l)
    idx_r = np.where(keep, cols[None, :], w)
    idx_r = np.minimum.accumulate(idx_r[:, ::-1], axis=1)[:, ::-1]
    rows = np.arange(h)[:, None]
    left_val = np.where(idx_l >= 0, disp[rows, np.clip(idx_l, 0, w - 1)], np.inf)
    right_val = np.where(idx_r < w, disp[rows, np.clip(idx_r, 0, w - 1)], np.inf)
    fill = np.minimum(left_val, right_val)
    out = disp.copy()
    target = valid & ~keep & np.isfinite(fill)
    out[target] = fill[target]
    return out
