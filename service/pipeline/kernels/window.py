"""Census, Birchfield-Tomasi and NCC costs written straight into row blocks, compiled with numba:
the same cells and float32 operations as ``matching_cost.census``, ``matching_cost.pixelwise``
and ``matching_cost.ncc`` (the reference, which fills the blocks one disparity box at a time), so
the same costs bit for bit (NCC: wherever SciPy's float64 running sums are exact,
``docs/kernels.md``).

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
def _census_cell(code_l, code_r, mask_l, mask_r, masked: bool, s: int, x: int, xr, scale, min_bits):  # pragma: no cover
    """One candidate's census cost (``census_block``'s) at right column ``xr``, ``INV`` under
    ``min_bits`` valid bits."""
    diff = code_l[s, x] ^ code_r[s, xr]
    if not masked:
        return np.float32(_popcount(diff)) * scale
    both = mask_l[s, x] & mask_r[s, xr]
    count = np.float32(_popcount(both))
    if count >= min_bits:
        return np.float32(_popcount(diff & both)) / max(count, np.float32(1.0))
    return INV


@njit(cache=True, nogil=True, inline="always")
def _bt_cell(grey_l, grey_r, min_l, max_l, min_r, max_r, s: int, x: int, xr, bt_scale):  # pragma: no cover
    """One candidate's BT cost (``bt_block``'s) at right column ``xr``."""
    il = grey_l[s, x]
    ir = grey_r[s, xr]
    a = max(il - max_r[s, xr], min_r[s, xr] - il)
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
                    v = _census_cell(code_l, code_r, mask_l, mask_r, masked, s, x, x - d, scale, min_bits)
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
                    v = _bt_cell(grey_l, grey_r, min_l, max_l, min_r, max_r, s, x, x - d, bt_scale)
                out[x] = v


@njit(cache=True, nogil=True, inline="always")
def _cells(lo, hi, lvalid, s: int, y: int, x: int, w: int, k: int) -> tuple[int, int]:  # pragma: no cover
    """The band cells [ja, jz) of pixel (strip row s, image row y, column x) of the banded
    layout that can be candidates: inside its interval, right pixel x - d inside the image, the
    left pixel valid (``_wanted`` but the right pixel's mask, which the cell loop reads)."""
    if not lvalid[y, x]:
        return 0, 0
    base = lo[s, x]
    ja = max(0, x - w + 1 - base)
    jz = min(min(k, hi[s, x] - base + 1), x - base + 1)
    return ja, max(ja, jz)


@njit(cache=True, nogil=True, inline="always")
def _run(flat, lo, hi, lvalid, s: int, y: int, x: int, w: int, k: int) -> tuple[int, int, int, int]:  # pragma: no cover
    """Pixel (s, y, x) of a banded kernel: its cells outside ``_cells``' run set to ``INV`` in
    ``flat`` (the layout flattened); returns (its first cell's index in ``flat``, the run's
    [ja, jz), the right column of its cell 0)."""
    at = (s * w + x) * k
    ja, jz = _cells(lo, hi, lvalid, s, y, x, w, k)
    for j in range(ja):
        flat[at + j] = INV
    for j in range(jz, k):
        flat[at + j] = INV
    return at, ja, jz, x - lo[s, x]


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
    disparity ``lo[s, x] + j``; every cell written. Each pixel's possible candidates are one run
    of cells (``_cells``), indexed unsigned (``docs/kernels.md``), its right mask a select."""
    rows, w, k = cost.shape
    masked = mask_l.shape[0] > 0
    flat = cost.reshape(rows * w * k)
    for s in prange(rows):
        y = y0 + s
        rv = rvalid[y]
        for x in range(w):
            at, ja, jz, xr0 = _run(flat, lo, hi, lvalid, s, y, x, w, k)
            for j in range(np.uint64(ja), np.uint64(jz)):
                xr = np.uint64(xr0) - j
                v = _census_cell(code_l, code_r, mask_l, mask_r, masked, s, x, xr, scale, min_bits)
                flat[np.uint64(at) + j] = v if rv[xr] else INV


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
    flat = cost.reshape(rows * w * k)
    for s in prange(rows):
        y = y0 + s
        rv = rvalid[y]
        for x in range(w):
            at, ja, jz, xr0 = _run(flat, lo, hi, lvalid, s, y, x, w, k)
            for j in range(np.uint64(ja), np.uint64(jz)):
                xr = np.uint64(xr0) - j
                v = _bt_cell(grey_l, grey_r, min_l, max_l, min_r, max_r, s, x, xr, bt_scale)
                flat[np.uint64(at) + j] = v if rv[xr] else INV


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
    column indices are looked up, not computed per neighbour; ``out`` C-contiguous."""
    h, w = image.shape
    half = window // 2
    cols = np.empty(w + 2 * half, np.int64)
    for u in range(w + 2 * half):
        cols[u] = _symmetric(u - half, w)
    for s in prange(r1 - r0):
        y = r0 + s
        # the row's codes built neighbour by neighbour over the whole row: each neighbour row
        # once with its border columns, then one vectorised pass per neighbour
        code = out[s]
        for x in range(w):
            code[x] = np.uint64(0)
        centre = np.empty(w, image.dtype)
        for x in range(w):
            centre[x] = image[y, x]
        padded = np.empty(w + 2 * half, image.dtype)
        k = 0
        for dy in range(window):
            yy = _symmetric(y + dy - half, h)
            for u in range(w + 2 * half):
                padded[u] = image[yy, cols[u]]
            for dx in range(window):
                if dy == half and dx == half:
                    continue
                nb = padded[dx : dx + w]
                bit = np.uint64(1) << np.uint64(k)
                for x in range(w):
                    hit = (nb[x] != 0) if mask else (nb[x] < centre[x])
                    code[x] |= bit if hit else np.uint64(0)
                k += 1


@njit(cache=True, nogil=True, inline="always")
def _term(kind: int, pl, pr, vl, vr, a: int, u: int, v: int) -> np.float32:  # pragma: no cover
    """One pixel pair's float32 term of an NCC window mean, at padded row ``a``, left column
    ``u``, right column ``v``: ``kind`` 0 the product l * r; with the pairs valid in both
    windows (b = vl * vr): 1 b, 2 l * b, 3 r * b, 4 (l * b) * l, 5 (r * b) * r, 6 (l * b) * r."""
    if kind == 0:
        return pl[a, u] * pr[a, v]
    b = vl[a, u] * vr[a, v]
    if kind == 1:
        return b
    if kind == 2:
        return pl[a, u] * b
    if kind == 3:
        return pr[a, v] * b
    if kind == 4:
        return (pl[a, u] * b) * pl[a, u]
    if kind == 5:
        return (pr[a, v] * b) * pr[a, v]
    return (pl[a, u] * b) * pr[a, v]


@njit(cache=True, nogil=True, inline="always")
def _window_mean(kind: int, pl, pr, vl, vr, s: int, u: int, v: int, win: int) -> np.float32:  # pragma: no cover
    """SciPy's ``uniform_filter`` of ``_term`` over the window whose top-left is padded row
    ``s``, left column ``u`` and right column ``v``, as the reference computes it: two passes
    (down the columns, then along the row), each pass's sums in float64, divided by the window
    and rounded to float32. SciPy keeps running sums where this adds each window afresh: the
    same value wherever those float64 sums are exact (``docs/kernels.md``)."""
    total = 0.0
    for dx in range(win):
        col = 0.0
        for dy in range(win):
            col += np.float64(_term(kind, pl, pr, vl, vr, s + dy, u + dx, v + dx))
        total += np.float64(np.float32(col / win))
    return np.float32(total / win)


@njit(cache=True, nogil=True, inline="always")
def _ncc_masked(pl, pr, vl, vr, s: int, x: int, d: int, win: int, eps, ww, enough) -> np.float32:  # pragma: no cover
    """One cell's NCC cost over the pixel pairs valid in both windows (``ZeroMeanNCC._masked``'s),
    ``INV`` where fewer than ``enough`` of the window's ``ww`` pairs are."""
    u, v = x, x - d
    n = _window_mean(1, pl, pr, vl, vr, s, u, v, win)
    if not n * ww >= enough:
        return INV
    safe = max(n, np.float32(1e-6))
    ml = _window_mean(2, pl, pr, vl, vr, s, u, v, win) / safe
    mr = _window_mean(3, pl, pr, vl, vr, s, u, v, win) / safe
    var_l = _window_mean(4, pl, pr, vl, vr, s, u, v, win) / safe - ml * ml
    var_r = _window_mean(5, pl, pr, vl, vr, s, u, v, win) / safe - mr * mr
    cov = _window_mean(6, pl, pr, vl, vr, s, u, v, win) / safe - ml * mr
    ncc = cov / np.sqrt((max(var_l, np.float32(0.0)) + eps) * (max(var_r, np.float32(0.0)) + eps))
    ncc = min(max(ncc, np.float32(-1.0)), np.float32(1.0))
    return (np.float32(1.0) - ncc) * np.float32(0.5)


@njit(cache=True, nogil=True, inline="always")
def _ncc_row(stats: tuple, s: int, d: int, xa: int, xb: int, win: int, scratch: tuple, out) -> None:  # pragma: no cover
    """Whole-window NCC costs (``ZeroMeanNCC._box``'s) of strip row ``s`` at disparity ``d``
    into ``out[x]`` for the image columns x in [xa, xb): ``_window_mean``'s two passes run
    along the row (each window column's mean once, shared by the windows that hold it), every
    loop on views from their first element (so that numba vectorises them); ``scratch``: rows
    (float64, float32, float64) of at least the row's padded width."""
    pl, pr, mean_l, mean_r, std_l, std_r = stats[:6]
    acc, cm, tot = scratch
    nu = xb - xa + win - 1
    nx = xb - xa
    col = acc[:nu]
    for u in range(nu):
        col[u] = 0.0
    for dy in range(win):
        a = pl[s + dy, xa : xa + nu]
        b = pr[s + dy, xa - d : xa - d + nu]
        for u in range(nu):
            col[u] += np.float64(a[u] * b[u])
    means = cm[:nu]
    for u in range(nu):
        means[u] = np.float32(col[u] / win)
    total = tot[:nx]
    for x in range(nx):
        total[x] = 0.0
    for dx in range(win):
        m = cm[dx : dx + nx]
        for x in range(nx):
            total[x] += np.float64(m[x])
    ml = mean_l[s, xa:xb]
    mr = mean_r[s, xa - d : xb - d]
    sl = std_l[s, xa:xb]
    sr = std_r[s, xa - d : xb - d]
    o = out[xa:xb]
    for x in range(nx):
        cross = np.float32(total[x] / win)
        cross = cross - ml[x] * mr[x]
        cross = cross / (sl[x] * sr[x])
        cross = min(max(cross, np.float32(-1.0)), np.float32(1.0))
        o[x] = (np.float32(1.0) - cross) * np.float32(0.5)


@njit(cache=True, parallel=True, nogil=True)
def ncc_block(
    cost: np.ndarray,
    y0: int,
    b0: int,
    off: int,
    lo: np.ndarray,
    hi: np.ndarray,
    lvalid: np.ndarray,
    rvalid: np.ndarray,
    stats: tuple,
    win: int,
    eps: np.float32,
    ww: np.float32,
    enough: np.float32,
) -> None:  # pragma: no cover - compiled
    """One block's NCC costs (``census_block``'s layout): ``stats`` the strip's padded images,
    window means and deviations, padded masks and whole-window flags (``ZeroMeanNCC._strip``;
    the masks empty without nodata). Each row's column means are computed once per disparity,
    over the columns its candidates span, and shared by the window's cells."""
    pl, pr, _, _, _, _, vl, vr, full_l, full_r = stats
    rows, kb, w = cost.shape
    masked = vl.shape[0] > 0
    for i in prange(rows):
        s = b0 + i
        y = y0 + s
        scratch = (np.empty(w + win, np.float64), np.empty(w + win, np.float32), np.empty(w, np.float64))
        for j in range(kb):
            d = off + j
            out = cost[i, j]
            xa, xb = w, -1
            for x in range(w):
                if _wanted(lo, hi, lvalid, rvalid, s, y, x, d, w):
                    xa = min(xa, x)
                    xb = x
            if xb >= 0:
                _ncc_row(stats, s, d, xa, xb + 1, win, scratch, out)
            for x in range(w):
                if not _wanted(lo, hi, lvalid, rvalid, s, y, x, d, w):
                    out[x] = INV
                elif masked and not (full_l[s, x] and full_r[s, x - d]):
                    out[x] = _ncc_masked(pl, pr, vl, vr, s, x, d, win, eps, ww, enough)


@njit(cache=True, parallel=True, nogil=True)
def ncc_banded(
    cost: np.ndarray,
    y0: int,
    lo: np.ndarray,
    hi: np.ndarray,
    lvalid: np.ndarray,
    rvalid: np.ndarray,
    stats: tuple,
    win: int,
    eps: np.float32,
    ww: np.float32,
    enough: np.float32,
) -> None:  # pragma: no cover - compiled
    """``ncc_block``'s costs on the banded layout (``census_banded``'s); every cell written.
    Each row's column means are computed once per disparity over the columns of the pixels
    that want it, then each pixel reads its cells' windows from them."""
    pl, pr, _, _, _, _, vl, vr, full_l, full_r = stats
    rows, w, k = cost.shape
    masked = vl.shape[0] > 0
    for s in prange(rows):
        y = y0 + s
        dmin, dmax = 0, -1
        for x in range(w):
            if lo[s, x] <= hi[s, x]:
                if dmax < dmin:
                    dmin, dmax = lo[s, x], hi[s, x]
                else:
                    dmin, dmax = min(dmin, lo[s, x]), max(dmax, hi[s, x])
        nd = dmax - dmin + 1
        first = np.full(max(nd, 0), w, np.int64)
        last = np.full(max(nd, 0), -1, np.int64)
        for x in range(w):
            out = cost[s, x]
            for j in range(k):
                out[j] = INV
                d = lo[s, x] + j
                if _wanted(lo, hi, lvalid, rvalid, s, y, x, d, w):
                    first[d - dmin] = min(first[d - dmin], x)
                    last[d - dmin] = x
        rowcost = np.empty((max(nd, 0), w), np.float32)
        scratch = (np.empty(w + win, np.float64), np.empty(w + win, np.float32), np.empty(w, np.float64))
        for e in range(nd):
            if last[e] >= 0:
                _ncc_row(stats, s, dmin + e, first[e], last[e] + 1, win, scratch, rowcost[e])
        for x in range(w):
            out = cost[s, x]
            for j in range(k):
                d = lo[s, x] + j
                if _wanted(lo, hi, lvalid, rvalid, s, y, x, d, w):
                    if masked and not (full_l[s, x] and full_r[s, x - d]):
                        out[j] = _ncc_masked(pl, pr, vl, vr, s, x, d, win, eps, ww, enough)
                    else:
                        out[j] = rowcost[d - dmin, x]


@njit(cache=True, parallel=True, nogil=True)
def ncc_window_stats(
    pad: np.ndarray, win: int, eps: np.float32, mean: np.ndarray, std: np.ndarray
) -> None:  # pragma: no cover
    """``ZeroMeanNCC._strip``'s window means and deviations of one image's strip: ``pad`` the
    strip's rows with ``win // 2`` rows and columns of symmetric border on each side, ``mean``
    and ``std`` (rows, W). SciPy's ``uniform_filter`` as ``_window_mean`` computes it (two passes,
    float64 sums, means rounded to float32), of the values and of their float32 squares; then
    std = sqrt(max(mean(v²) - mean², 0) + eps) in float32."""
    n, w = mean.shape
    nu = w + win - 1
    for s in prange(n):
        a1 = np.zeros(nu, np.float64)
        a2 = np.zeros(nu, np.float64)
        for dy in range(win):
            row = pad[s + dy, :nu]
            for u in range(nu):
                v = row[u]
                a1[u] += np.float64(v)
                a2[u] += np.float64(v * v)
        t1 = np.empty(nu, np.float32)
        t2 = np.empty(nu, np.float32)
        for u in range(nu):
            t1[u] = np.float32(a1[u] / win)
            t2[u] = np.float32(a2[u] / win)
        b1 = np.zeros(w, np.float64)
        b2 = np.zeros(w, np.float64)
        for dx in range(win):
            c1 = t1[dx : dx + w]
            c2 = t2[dx : dx + w]
            for x in range(w):
                b1[x] += np.float64(c1[x])
                b2[x] += np.float64(c2[x])
        m_out = mean[s]
        s_out = std[s]
        for x in range(w):
            m = np.float32(b1[x] / win)
            var = np.float32(b2[x] / win) - m * m
            m_out[x] = m
            s_out[x] = np.sqrt(max(var, np.float32(0.0)) + eps)
