"""Median filter on disparity maps that may hold NaN (nodata)."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from scipy.ndimage import maximum_filter, median_filter

from service.pipeline.kernels import compiled


def median(disp: np.ndarray, size: int = 3) -> np.ndarray:
    """size x size median; pixels with NaN in their window keep their own value."""
    if size <= 1:
        return disp
    nan = np.isnan(disp)
    filtered = median_filter(np.where(nan, 0, disp), size=size, mode="nearest")
    near_nan = maximum_filter(nan, size=size, mode="nearest")
    return np.where(near_nan, disp, filtered).astype(np.float32)


def _sortable(values: np.ndarray, shift: int, slot: np.ndarray) -> np.ndarray:
    """int64 keys of float32 ``values`` (NaN excluded by the caller) in the values' order, ties
    in ``slot`` order: the IEEE bits as a signed int32 with the negatives' magnitude bits flipped,
    shifted left by ``shift`` bits that hold ``slot``."""
    bits = values.view(np.int32)
    flip = np.right_shift(bits, 31)  # -1 for negative values, 0 else
    np.bitwise_and(flip, np.int32(0x7FFFFFFF), out=flip)
    np.bitwise_xor(bits, flip, out=flip)
    keys = flip.astype(np.int64)
    np.left_shift(keys, shift, out=keys)
    np.bitwise_or(keys, slot, out=keys)
    return keys


def _value_of(keys: np.ndarray, shift: int) -> np.ndarray:
    """The float32 values of ``_sortable`` keys."""
    v = np.right_shift(keys, shift).astype(np.int32)
    flip = np.right_shift(v, 31)
    np.bitwise_and(flip, np.int32(0x7FFFFFFF), out=flip)
    return np.bitwise_xor(v, flip, out=flip).view(np.float32)


def weighted_median(
    disp: np.ndarray,
    guide: np.ndarray,
    radius: int = 3,
    sigma_grey: float = 0.04,
    sigma_px: float = 3.0,
    pixels_per_chunk: int = 4096,
    threads: int = 2,
    kernels: str | None = None,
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
    as int64. ``kernels``: numpy (here, the reference) or numba (``kernels.filters``: the same
    map, bit for bit)."""
    if radius < 1:
        return disp
    h, w = disp.shape
    offsets = [(dy, dx) for dy in range(-radius, radius + 1) for dx in range(-radius, radius + 1)]
    side = 2 * radius + 1
    k = len(offsets)
    shift = int(k - 1).bit_length()
    dpad = np.pad(disp.astype(np.float32, copy=False), radius, mode="constant", constant_values=np.nan)
    gpad = np.pad(guide.astype(np.float32, copy=False), radius, mode="edge")
    spatial = np.array([np.hypot(dy, dx) / sigma_px for dy, dx in offsets], np.float32)
    out = disp.astype(np.float32, copy=True)
    if compiled(kernels):
        _compiled_median(dpad, gpad, np.float32(sigma_grey), spatial, radius, out)
        return out
    slot = np.arange(k, dtype=np.int64)
    rows_per_chunk = max(1, pixels_per_chunk // w)

    def chunk_median(y0: int) -> None:
        y1 = min(h, y0 + rows_per_chunk)
        n = y1 - y0
        # each pixel's window, neighbours in ``offsets`` order (row-major)
        vals = np.empty((n, w, side, side), np.float32)
        wts = np.empty((n, w, side, side), np.float32)
        np.copyto(vals, sliding_window_view(dpad[y0 : y1 + 2 * radius], (side, side)))
        centre = gpad[y0 + radius : y1 + radius, radius : radius + w, None, None]
        np.subtract(sliding_window_view(gpad[y0 : y1 + 2 * radius], (side, side)), centre, out=wts)
        vals, wts = vals.reshape(n, w, k), wts.reshape(n, w, k)
        np.abs(wts, out=wts)
        wts /= np.float32(sigma_grey)
        wts += spatial
        np.negative(wts, out=wts)
        np.exp(wts, out=wts)
        nan = np.isnan(vals)
        np.copyto(wts, 0.0, where=nan)
        np.copyto(vals, np.inf, where=nan)  # sorted last, with no weight
        keys = _sortable(vals, shift, slot).reshape(-1, k)
        keys.sort(axis=-1)
        # each window's weights in its values' order, gathered flat: row r's slot s is r * k + s
        flat = np.bitwise_and(keys, (1 << shift) - 1)
        flat += np.arange(0, flat.size, k, dtype=np.int64)[:, None]
        cw = np.take(wts.reshape(-1), flat)
        np.cumsum(cw, axis=-1, out=cw)
        idx = (cw < 0.5 * cw[:, -1:]).sum(axis=-1)
        np.minimum(idx, k - 1, out=idx)
        med = _value_of(keys[np.arange(keys.shape[0]), idx], shift).reshape(n, w)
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


#: bytes of neighbour weights the compiled median holds at a time (rows of (W, K) float32)
COMPILED_CHUNK_BYTES = 8 << 20


def _compiled_median(dpad, gpad, sigma_grey, spatial, radius: int, out: np.ndarray) -> None:
    """``weighted_median`` by the compiled kernels, in place on ``out``: each chunk of rows'
    weights as exponents (``kernels.filters.exponents``), NumPy's ``exp`` of them (the
    reference's), then the medians (``kernels.filters.medians``)."""
    from service.pipeline.kernels.filters import exponents, medians

    h, w = out.shape
    k = spatial.size
    rows = max(1, min(h, COMPILED_CHUNK_BYTES // (4 * w * k)))
    buf = np.empty((rows, w, k), np.float32)
    dpad, gpad = np.ascontiguousarray(dpad), np.ascontiguousarray(gpad)
    bits = dpad.view(np.int32)
    for y0 in range(0, h, rows):
        t = buf[: min(rows, h - y0)]
        exponents(gpad, y0, radius, sigma_grey, spatial, t)
        np.exp(t, out=t)
        medians(dpad, bits, t, y0, radius, out)
