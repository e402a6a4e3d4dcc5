"""Median filter on disparity maps that may hold NaN (nodata)."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
from scipy.ndimage import maximum_filter, median_filter


def median(disp: np.ndarray, size: int = 3) -> np.ndarray:
    """size x size median; pixels with NaN in their window keep their own value."""
    if size <= 1:
        return disp
    nan = np.isnan(disp)
    filtered = median_filter(np.where(nan, 0, disp), size=size, mode="nearest")
    near_nan = maximum_filter(nan, size=size, mode="nearest")
    return np.where(near_nan, disp, filtered).astype(np.float32)


def _sortable(values: np.ndarray) -> np.ndarray:
    """float32 -> uint32 keys in the same order (IEEE sign flip), NaN excluded by the caller."""
    bits = values.view(np.uint32)
    return np.where(bits >> 31, ~bits, bits | np.uint32(0x80000000))


def weighted_median(
    disp: np.ndarray,
    guide: np.ndarray,
    radius: int = 3,
    sigma_grey: float = 0.04,
    sigma_px: float = 3.0,
    pixels_per_chunk: int = 4096,
    threads: int = 2,
) -> np.ndarray:
    """Joint weighted median of ``disp`` over (2 radius + 1)² windows, each neighbour weighted
    by exp(-|guide(p) - guide(q)| / sigma_grey - |p - q| / sigma_px) (guide in 0..1 grey).

    At a depth jump the pixels of the other surface differ in grey, so they weigh little and
    the jump stays on the image edge instead of spreading by half a window (Ma et al., CVPR
    2013, "Constant time weighted median filtering for stereo matching"). NaN neighbours have
    no weight; NaN pixels stay NaN. Vectorised over chunks of whole rows, about
    ``pixels_per_chunk`` pixels each (about 45 bytes per pixel and neighbour: 9 MB per chunk at
    the default 7 x 7, whatever the image size), ``threads`` chunks at a time (NumPy's sorts and
    gathers release the GIL); each pixel's window is one row of (value, neighbour) keys sorted
    as int64."""
    if radius < 1:
        return disp
    h, w = disp.shape
    offsets = [(dy, dx) for dy in range(-radius, radius + 1) for dx in range(-radius, radius + 1)]
    k = len(offsets)
    shift = int(k - 1).bit_length()
    dpad = np.pad(disp.astype(np.float32, copy=False), radius, mode="constant", constant_values=np.nan)
    gpad = np.pad(guide.astype(np.float32, copy=False), radius, mode="edge")
    spatial = np.array([np.hypot(dy, dx) / sigma_px for dy, dx in offsets], np.float32)
    slot = np.arange(k, dtype=np.int64)
    out = disp.astype(np.float32, copy=True)
    rows_per_chunk = max(1, pixels_per_chunk // w)

    def chunk_median(y0: int) -> None:
        y1 = min(h, y0 + rows_per_chunk)
        n = y1 - y0
        vals = np.empty((n, w, k), np.float32)
        wts = np.empty((n, w, k), np.float32)
        centre = gpad[y0 + radius : y1 + radius, radius : radius + w]
        for i, (dy, dx) in enumerate(offsets):
            ys, xs = y0 + radius + dy, radius + dx
            vals[:, :, i] = dpad[ys : ys + n, xs : xs + w]
            wts[:, :, i] = gpad[ys : ys + n, xs : xs + w] - centre
        np.abs(wts, out=wts)
        wts /= np.float32(sigma_grey)
        wts += spatial
        np.negative(wts, out=wts)
        np.exp(wts, out=wts)
        nan = np.isnan(vals)
        wts[nan] = 0.0
        vals[nan] = np.inf  # sorted last, with no weight
        keys = (_sortable(vals).astype(np.int64) << shift) | slot
        keys.sort(axis=-1)
        order = keys & ((1 << shift) - 1)
        cw = np.take_along_axis(wts, order, axis=-1)
        np.cumsum(cw, axis=-1, out=cw)
        idx = (cw < 0.5 * cw[..., -1:]).sum(axis=-1, keepdims=True)
        np.minimum(idx, k - 1, out=idx)
        med = np.take_along_axis(vals, np.take_along_axis(order, idx, axis=-1), axis=-1)[..., 0]
        chunk = out[y0:y1]
        keep = np.isfinite(chunk) & np.isfinite(med)
        chunk[keep] = med[keep]

    starts = range(0, h, rows_per_chunk)
    if threads > 1 and len(starts) > 1:
        with ThreadPoolExecutor(threads) as pool:
            list(pool.map(chunk_median, starts))  # chunks write disjoint rows of ``out``
    else:
        for y0 in starts:
            chunk_median(y0)
    return out
