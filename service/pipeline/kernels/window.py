"""Census and Birchfield-Tomasi costs written straight into row blocks, compiled with numba: the
same cells and float32 operations as ``matching_cost.census`` and ``matching_cost.pixelwise``
(the reference, which fills the blocks one disparity box at a time), so the same costs bit for
bit.

Blocks are (rows, K_b, W) disparity-major (``volume.RowBlock``): cell (i, j, x) of a block at
band offset ``off`` is disparity ``off + j`` (pixels) of strip row ``b0 + i``; the ``_banded``
kernels write the banded layout instead (``volume.BandedVolume``: (rows, W, K), each pixel's
cells from its interval's start), the same costs cell by cell. A cell gets a cost
when its disparity lies in the pixel's interval [lo, hi], its right pixel x - d is inside the
image and both pixels are valid; every other cell is ``INV``.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from service.pipeline.kernels import INVALID as INV


@njit(cache=True, nogil=True, inline="always")
def _popcount(v: np.uint64) -> int:  # pragma: no cover - compiled
    """Set bits of a 64-bit code (the SWAR sum, which LLVM turns into popcnt where it exists)."""
    v = v - ((v >> np.uint64(1)) & np.uint64(0x5555555555555555))
    v = (v & np.uint64(0x3333333333333333)) + ((v >> np.uint64(2)) & np.uint64(0x3333333333333333))
    v = (v + (v >> np.uint64(4))) & np.uint64(0x0F0F0F0F0F0F0F0F)
    return int((v * np.uint64(0x0101010101010101)) >> np.uint64(56))


@njit(cache=True, nogil=True, inline="always")
def _wanted(lo, hi, lvalid, rvalid, s: int, y: int, x: int, d: int, w: int) -> bool:  # pragma: no cover
    """Whether cell (strip row s, image row y, column x, disparity d) is a candidate."""
    xr = x - d
    return lo[s, x] <= d and d <= hi[s, x] and xr >= 0 and xr < w and lvalid[y, x] and rvalid[y, xr]


@njit(cache=True, nogil=True, inline="always")
def _census_cell(
    code_l, code_r, mask_l, mask_r, masked: bool, s: int, x: int, d: int, scale, min_bits
):  # pragma: no cover
    """One candidate's census cost (``census_block``'s), ``INV`` under ``min_bits`` valid bits."""
    diff = code_l[s, x] ^ code_r[s, x - d]
    if not masked:
        return np.float32(_popcount(diff)) * scale
    both = mask_l[s, x] & mask_r[s, x - d]
    count = np.float32(_popcount(both))
    if count >= min_bits:
        return np.float32(_popcount(diff & both)) / max(count, np.float32(1.0))
    return INV


@njit(cache=True, nogil=True, inline="always")
def _bt_cell(grey_l, grey_r, min_l, max_l, min_r, max_r, s: int, x: int, d: int, bt_scale):  # pragma: no cover
    """One candidate's BT cost (``bt_block``'s)."""
    il = grey_l[s, x]
    ir = grey_r[s, x - d]
    a = max(il - max_r[s, x - d], min_r[s, x - d] - il)
    b = max(ir - max_l[s, x], min_l[s, x] - ir)
    return min(max(min(a, b), np.float32(0.0)) / bt_scale, np.float32(1.0))


@njit(cache=True, parallel=True, nogil=True)
def census_block(
    cost: np.ndarray,
    y0: int,
    b0: int,
    off: int,
    lo: np.ndarray,
    hi: np.ndarray,
    lvalid: np.ndarray,
    rvalid: np.ndarray,
    code_l: np.ndarray,
    code_r: np.ndarray,
    mask_l: np.ndarray,
    mask_r: np.ndarray,
    scale: np.float32,
    min_bits: float,
) -> None:  # pragma: no cover - compiled
    """One block's census costs: Hamming(code_l(x), code_r(x - d)) * ``scale``; with nodata
    (``mask_l`` not empty: each code's bits whose neighbour is valid) the distance over the bits
    valid in both windows / their count, no candidate under ``min_bits`` of them. ``y0``: the
    strip's first image row (the masks are the whole level's); codes and intervals are the
    strip's."""
    rows, kb, w = cost.shape
    masked = mask_l.shape[0] > 0
    for i in prange(rows):
        s = b0 + i
        y = y0 + s
        for j in range(kb):
            d = off + j
            out = cost[i, j]
            for x in range(w):
                v = INV
                if _wanted(lo, hi, lvalid, rvalid, s, y, x, d, w):
                    v = _census_cell(code_l, code_r, mask_l, mask_r, masked, s, x, d, scale, min_bits)
                out[x] = v


@njit(cache=True, parallel=True, nogil=True)
def bt_block(
    cost: np.ndarray,
    y0: int,
    b0: int,
    off: int,
    lo: np.ndarray,
    hi: np.ndarray,
    lvalid: np.ndarray,
    rvalid: np.ndarray,
    grey_l: np.ndarray,
    grey_r: np.ndarray,
    min_l: np.ndarray,
    max_l: np.ndarray,
    min_r: np.ndarray,
    max_r: np.ndarray,
    bt_scale: np.float32,
) -> None:  # pragma: no cover - compiled
    """One block's BT costs: min(1, max(0, min(a, b)) / ``bt_scale``), a the left grey against
    the right's half-pixel range at x - d, b the right grey against the left's at x."""
    rows, kb, w = cost.shape
    for i in prange(rows):
        s = b0 + i
        y = y0 + s
        for j in range(kb):
            d = off + j
            out = cost[i, j]
            for x in range(w):
                v = INV
                if _wanted(lo, hi, lvalid, rvalid, s, y, x, d, w):
                    v = _bt_cell(grey_l, grey_r, min_l, max_l, min_r, max_r, s, x, d, bt_scale)
                out[x] = v


@njit(cache=True, parallel=True, nogil=True)
def census_banded(
    cost: np.ndarray,
    y0: int,
    lo: np.ndarray,
    hi: np.ndarray,
    lvalid: np.ndarray,
    rvalid: np.ndarray,
    code_l: np.ndarray,
    code_r: np.ndarray,
    mask_l: np.ndarray,
    mask_r: np.ndarray,
    scale: np.float32,
    min_bits: float,
) -> None:  # pragma: no cover - compiled
    """``census_block``'s costs on the banded layout: ``cost`` (rows, W, K), cell (s, x, j) for
    disparity ``lo[s, x] + j``; every cell written."""
    rows, w, k = cost.shape
    masked = mask_l.shape[0] > 0
    for s in prange(rows):
        y = y0 + s
        for x in range(w):
            out = cost[s, x]
            base = lo[s, x]
            for j in range(k):
                d = base + j
                v = INV
                if _wanted(lo, hi, lvalid, rvalid, s, y, x, d, w):
                    v = _census_cell(code_l, code_r, mask_l, mask_r, masked, s, x, d, scale, min_bits)
                out[j] = v


@njit(cache=True, parallel=True, nogil=True)
def bt_banded(
    cost: np.ndarray,
    y0: int,
    lo: np.ndarray,
    hi: np.ndarray,
    lvalid: np.ndarray,
    rvalid: np.ndarray,
    grey_l: np.ndarray,
    grey_r: np.ndarray,
    min_l: np.ndarray,
    max_l: np.ndarray,
    min_r: np.ndarray,
    max_r: np.ndarray,
    bt_scale: np.float32,
) -> None:  # pragma: no cover - compiled
    """``bt_block``'s costs on the banded layout (``census_banded``'s); every cell written."""
    rows, w, k = cost.shape
    for s in prange(rows):
        y = y0 + s
        for x in range(w):
            out = cost[s, x]
            base = lo[s, x]
            for j in range(k):
                d = base + j
                v = INV
                if _wanted(lo, hi, lvalid, rvalid, s, y, x, d, w):
                    v = _bt_cell(grey_l, grey_r, min_l, max_l, min_r, max_r, s, x, d, bt_scale)
                out[j] = v


@njit(cache=True, nogil=True, inline="always")
def _symmetric(i: int, n: int) -> int:  # pragma: no cover - compiled
    """``ncc.symmetric_index`` of one index: d c b a | a b c d | d c b a."""
    period = 2 * n
    i = i % period
    return period - 1 - i if i >= n else i


@njit(cache=True, parallel=True, nogil=True)
def census_codes(
    image: np.ndarray, r0: int, r1: int, window: int, mask: bool, out: np.ndarray
) -> None:  # pragma: no cover - compiled
    """out[s, x]: bit k set where the k-th neighbour (row-major over the window, centre left out)
    of image pixel (r0 + s, x) is below it or, for a ``mask`` (``image`` then bool), is true;
    the image's symmetric borders (``Census.codes`` and ``Census.valid_codes``). The border's
    column indices are looked up, not computed per neighbour."""
    h, w = image.shape
    half = window // 2
    cols = np.empty(w + 2 * half, np.int64)
    for u in range(w + 2 * half):
        cols[u] = _symmetric(u - half, w)
    for s in prange(r1 - r0):
        y = r0 + s
        rows = np.empty(window, np.int64)
        for dy in range(window):
            rows[dy] = _symmetric(y + dy - half, h)
        for x in range(w):
            centre = image[y, x]
            code = np.uint64(0)
            k = 0
            for dy in range(window):
                yy = rows[dy]
                for dx in range(window):
                    if dy == half and dx == half:
                        continue
                    nb = image[yy, cols[x + dx]]
                    if (nb != 0) if mask else (nb < centre):
                        code |= np.uint64(1) << np.uint64(k)
                    k += 1
            out[s, x] = code
