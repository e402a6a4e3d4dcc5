"""Left-right consistency, occlusion and the filling of pixels that no right pixel matches."""

from __future__ import annotations

import numpy as np

from service.pipeline.kernels import compiled


def left_right_check(
    disp_left: np.ndarray, disp_right: np.ndarray, threshold: float = 1.0, kernels: str | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(occluded, mismatched) boolean (H, W) from the left and right disparities.

    ``disp_right`` is the right view's disparity: right (x, y) matches left (x + d, y).
    A left pixel fails the check when its right match x - d has no disparity or one that
    differs by more than ``threshold``. After Hirschmueller (2008), a failed pixel is
    occluded when no right pixel maps onto it (within ``threshold``), and mismatched when
    some right pixel does (it could have been matched). NaN left pixels are neither.
    ``kernels``: numpy (here, the reference) or numba (``kernels.validation``: the same masks).
    """
    h, w = disp_left.shape
    if compiled(kernels):
        from service.pipeline.kernels.validation import left_right

        occ, mism = np.empty((h, w), bool), np.empty((h, w), bool)
        dl = np.ascontiguousarray(disp_left, np.float32)
        left_right(
            dl, np.ascontiguousarray(disp_right, np.float32), np.float32(threshold), int(np.floor(threshold)), occ, mism
        )
        return occ, mism
    rows = np.broadcast_to(np.arange(h)[:, None], (h, w))
    cols = np.arange(w, dtype=np.float32)[None, :]
    have = np.isfinite(disp_left)
    xr = np.rint(cols - np.where(have, disp_left, 0)).astype(np.int64)
    inside = have & (xr >= 0) & (xr < w)
    dr = np.full((h, w), np.nan, np.float32)
    dr[inside] = disp_right[rows[inside], xr[inside]]
    agree = inside & (np.abs(dr - disp_left) <= threshold)
    fail = have & ~agree
    # Left pixels that some right pixel maps onto: x = xr + d_right.
    have_r = np.isfinite(disp_right)
    target = cols + np.where(have_r, disp_right, 0)
    reached = np.zeros((h, w), bool)
    reach = int(np.floor(threshold))
    for t in range(-reach, reach + 1):
        xt = np.rint(target + t).astype(np.int64)
        ok = have_r & (xt >= 0) & (xt < w)
        reached[rows[ok], xt[ok]] = True
    occluded = fail & ~reached
    mismatched = fail & reached
    return occluded, mismatched


def _nearest_kept(disp: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Along each row, the nearest kept disparity on the left and on the right (inf if none)."""
    h, w = disp.shape
    cols = np.arange(w)
    idx_l = np.where(keep, cols[None, :], -1)
    np.maximum.accumulate(idx_l, axis=1, out=idx_l)
    idx_r = np.where(keep, cols[None, :], w)
    idx_r = np.minimum.accumulate(idx_r[:, ::-1], axis=1)[:, ::-1]
    rows = np.arange(h)[:, None]
    left_val = np.where(idx_l >= 0, disp[rows, np.clip(idx_l, 0, w - 1)], np.inf)
    right_val = np.where(idx_r < w, disp[rows, np.clip(idx_r, 0, w - 1)], np.inf)
    return left_val, right_val


def fill_invalid(
    disp: np.ndarray, occluded: np.ndarray, mismatched: np.ndarray, valid: np.ndarray, kernels: str | None = None
) -> np.ndarray:
    """Fill failed pixels along each row from the nearest kept disparities on both sides.

    Occluded pixels take the farther (smaller) of the two, the background side
    (Hirschmueller 2008); mismatched pixels take the median of the two and their own value.
    ``valid`` marks the pixels that must end with a value; a side with no kept value is
    ignored, and rows with no kept value at all are left as they are. ``kernels``: numpy (here,
    the reference) or numba (``kernels.validation``: the same map).
    """
    if compiled(kernels):
        from service.pipeline.kernels.validation import fill

        out = np.array(disp, np.float32, order="C")
        c = np.ascontiguousarray
        fill(c(disp, np.float32), c(occluded, bool), c(mismatched, bool), c(valid, bool), out)
        return out
    keep = np.isfinite(disp) & ~occluded & ~mismatched
    left_val, right_val = _nearest_kept(disp, keep)
    out = disp.copy()
    background = np.minimum(left_val, right_val)
    target = valid & occluded & ~keep & np.isfinite(background)
    out[target] = background[target]
    # one-sided neighbours: the median of (own, side, side) is the side's value
    lv = np.where(np.isfinite(left_val), left_val, right_val)
    rv = np.where(np.isfinite(right_val), right_val, left_val)
    own = np.where(np.isfinite(disp), disp, lv)
    med = np.maximum(np.minimum(lv, rv), np.minimum(np.maximum(lv, rv), own))
    target = valid & mismatched & ~occluded & np.isfinite(med)
    out[target] = med[target]
    return out
