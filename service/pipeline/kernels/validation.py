"""The left-right check and the fill of failed pixels compiled with numba: the same comparisons,
roundings and picks as ``service.pipeline.validation`` (the reference), so the same masks and
disparities bit for bit. Maps are (H, W) float32, NaN where there is no disparity; the right
view's map is in its own columns (right (x, y) matches left (x + d, y)).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(cache=True, parallel=True, nogil=True)
def left_right(
    disp_left: np.ndarray,
    disp_right: np.ndarray,
    threshold: np.float32,
    reach: int,
    occluded: np.ndarray,
    mismatched: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """``validation.left_right_check`` row by row: a left pixel fails where its right match
    x - d (rounded half to even) has no disparity or one more than ``threshold`` away; a failed
    pixel is occluded where no right pixel maps onto it within ``reach`` (floor of the
    threshold) columns, else mismatched."""
    h, w = disp_left.shape
    for y in prange(h):
        reached = np.zeros(w, np.bool_)
        for x in range(w):
            dr = disp_right[y, x]
            if np.isfinite(dr):
                target = np.float32(x) + dr
                for t in range(-reach, reach + 1):
                    xt = int(np.rint(target + np.float32(t)))
                    if 0 <= xt < w:
                        reached[xt] = True
        for x in range(w):
            dl = disp_left[y, x]
            fail = False
            if np.isfinite(dl):
                xr = int(np.rint(np.float32(x) - dl))
                fail = True
                if 0 <= xr < w:
                    other = disp_right[y, xr]
                    fail = not (abs(other - dl) <= threshold)
            occluded[y, x] = fail and not reached[x]
            mismatched[y, x] = fail and reached[x]


@njit(cache=True, parallel=True, nogil=True)
def fill(
    disp: np.ndarray, occluded: np.ndarray, mismatched: np.ndarray, valid: np.ndarray, out: np.ndarray
) -> None:  # pragma: no cover - compiled
    """``validation.fill_invalid`` row by row into ``out`` (a copy of ``disp``): each valid failed
    pixel from the nearest kept disparities on its left and its right (inf where a side has
    none): occluded ones the smaller, mismatched ones the median of both and their own value."""
    h, w = disp.shape
    inf = np.float32(np.inf)
    for y in prange(h):
        right_val = np.empty(w, np.float32)
        nearest = inf
        for x in range(w - 1, -1, -1):
            d = disp[y, x]
            if np.isfinite(d) and not occluded[y, x] and not mismatched[y, x]:
                nearest = d
            right_val[x] = nearest
        left = inf
        for x in range(w):
            d = disp[y, x]
            keep = np.isfinite(d) and not occluded[y, x] and not mismatched[y, x]
            if keep:
                left = d
            right = right_val[x]
            if not valid[y, x] or keep:
                continue
            if occluded[y, x]:
                background = min(left, right)
                if np.isfinite(background):
                    out[y, x] = background
            elif mismatched[y, x]:
                lv = left if np.isfinite(left) else right
                rv = right if np.isfinite(right) else left
                own = d if np.isfinite(d) else lv
                med = max(min(lv, rv), min(max(lv, rv), own))
                if np.isfinite(med):
                    out[y, x] = med
