"""The guided weighted median compiled with numba: the same windows, weights, order and float32
sums as ``service.pipeline.filters.weighted_median`` (the reference), so the same disparities bit
for bit.

The weights' exponentials stay NumPy's (``np.exp``: its float32 results differ from the libm
exponential numba calls in about half the arguments): ``exponents`` writes each neighbour's
exponent, the caller takes ``np.exp`` of them in place, and ``medians`` sorts and picks. A
pixel's window is its (2 r + 1)² neighbours in row-major order; each is keyed as the reference
keys it (the value's float32 bits made sortable, then its slot), so ties fall the same way.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(cache=True, parallel=True, nogil=True)
def exponents(
    gpad: np.ndarray, y0: int, radius: int, sigma_grey: np.float32, spatial: np.ndarray, out: np.ndarray
) -> None:  # pragma: no cover - compiled
    """out[i, x, s] = -(|guide(q) - guide(p)| / ``sigma_grey`` + ``spatial[s]``), p the pixel
    (y0 + i, x), q its neighbour of slot s; ``gpad`` the guide with ``radius`` edge pixels on
    each side (the reference's ``np.pad(mode="edge")``)."""
    n, w, k = out.shape
    side = 2 * radius + 1
    for i in prange(n):
        y = y0 + i
        for x in range(w):
            c = gpad[y + radius, x + radius]
            o = out[i, x]
            for dy in range(side):
                row = gpad[y + dy, x : x + side]
                sp = spatial[dy * side : dy * side + side]
                oo = o[dy * side : dy * side + side]
                for dx in range(side):
                    oo[dx] = -(abs(row[dx] - c) / sigma_grey + sp[dx])


#: a sliding window's key: the value's sortable bits, then the neighbour's row in the window
#: (``_ROW_BITS``), then its padded column (``_COL_BITS``): within one window the reference's
#: order (value, then row-major slot)
_ROW_BITS = 5
_COL_BITS = 20
_COL_MASK = (1 << _COL_BITS) - 1
_ROW_MASK = (1 << _ROW_BITS) - 1
#: a sentinel above every key
_LAST = np.int64(np.iinfo(np.int64).max)


@njit(cache=True, nogil=True, inline="always")
def _key(dpad: np.ndarray, dbits: np.ndarray, r: int, dy: int, u: int) -> np.int64:  # pragma: no cover - compiled
    """The key of padded pixel (r + dy, u), a window's row ``dy``: a NaN as +inf, a negative
    value's magnitude bits flipped (``filters._sortable``), so that keys sort in value order."""
    if np.isnan(dpad[r + dy, u]):
        bits = np.int64(0x7F800000)
    else:
        bits = np.int64(dbits[r + dy, u])
        if bits < 0:
            bits = bits ^ np.int64(0x7FFFFFFF)
    return (((bits << _ROW_BITS) | dy) << _COL_BITS) | u


@njit(cache=True, nogil=True, inline="always")
def _insert(keys: np.ndarray, n: int, key: np.int64) -> None:  # pragma: no cover - compiled
    """Insert ``key`` into the sorted keys[:n]."""
    j = n
    while j > 0 and keys[j - 1] > key:
        keys[j] = keys[j - 1]
        j -= 1
    keys[j] = key


@njit(cache=True, parallel=True, nogil=True)
def medians(
    dpad: np.ndarray, dbits: np.ndarray, weights: np.ndarray, y0: int, radius: int, out: np.ndarray
) -> None:  # pragma: no cover - compiled
    """The weighted medians of rows y0 .. y0 + n of ``out`` (n = ``weights.shape[0]``), in place
    where both the pixel and its median are finite: ``dpad`` the disparity with ``radius`` NaN
    pixels on each side, ``dbits`` the same array viewed as int32, ``weights`` (n, W, K) each
    neighbour's weight by slot (NaN neighbours get none and sort last, as +inf). Per pixel: its
    window's keys in order (kept sorted along the row: the column that leaves is dropped, the one
    that enters merged in), the weights summed in float32 in that order, the first neighbour whose
    running sum is not below half the total (the last, if none)."""
    n, w, k = weights.shape
    side = 2 * radius + 1
    half = np.float32(0.5)
    for i in prange(n):
        y = y0 + i
        keys = np.empty(k, np.int64)
        # the keys that stay and the column that enters, each with a sentinel past its end
        kept = np.empty(k + 1, np.int64)
        col = np.empty(side + 1, np.int64)
        cw = np.empty(k, np.float32)
        filled = 0
        for u in range(side):
            for dy in range(side):
                _insert(keys, filled, _key(dpad, dbits, y, dy, u))
                filled += 1
        for x in range(w):
            if x > 0:  # padded column x - 1 leaves, x + side - 1 enters; no branch per key
                m = 0
                for j in range(k):
                    kept[m] = keys[j]
                    m += (keys[j] & _COL_MASK) != x - 1
                for dy in range(side):
                    _insert(col, dy, _key(dpad, dbits, y, dy, x + side - 1))
                kept[m] = _LAST
                col[side] = _LAST
                a, b = 0, 0
                for j in range(k):
                    ka, kb = kept[a], col[b]
                    first = ka < kb
                    keys[j] = ka if first else kb
                    a += first
                    b += not first
            if not np.isfinite(out[y, x]):
                continue
            wt = weights[i, x]
            run = np.float32(0.0)
            for j in range(k):
                u = keys[j] & _COL_MASK
                dy = (keys[j] >> _COL_BITS) & _ROW_MASK
                weight = np.float32(0.0) if np.isnan(dpad[y + dy, u]) else wt[dy * side + u - x]
                run = weight if j == 0 else run + weight
                cw[j] = run
            # the count of running sums below half the total: they only grow, so the first not below
            limit = half * run
            lo, hi = 0, k - 1
            while lo < hi:
                mid = (lo + hi) // 2
                if cw[mid] < limit:
                    lo = mid + 1
                else:
                    hi = mid
            idx = lo
            u = keys[idx] & _COL_MASK
            dy = (keys[idx] >> _COL_BITS) & _ROW_MASK
            med = dpad[y + dy, u]
            if np.isfinite(med):
                out[y, x] = med
