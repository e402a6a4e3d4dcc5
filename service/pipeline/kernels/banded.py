"""SGM on the banded layout itself, compiled: each pixel's recurrence runs over its own
interval's cells only, not over its row block's band.

A row block's band spans every interval of its 16 rows, so on a scene of many heights it is
several times a pixel's own interval (``python -m benchmarks.sgm_throughput`` prints both);
here a path's L of a pixel holds the cells [0, width) of its interval (disparity
``offset + j``), and every other cell of the band counts as ``INVALID``, which is what the row
blocks hold there (a cell whose cost is ``INVALID`` has ``L == INVALID`` exactly in float32). The
per-cell operations and their order are ``kernels.sgm``'s, so the sums are bit for bit the row
blocks' (``tests/pipeline/test_kernels.py``): per cell of a path,
``L = min(min(L[d - 1], L[d + 1]) + P1, L[d], m + P2) - m + C``, the three downward paths'
L summed ((L0 + L1) + L2) into the sums, then the upward ones, then the horizontal pair summed
apart and added; non-candidates (cost at or above the threshold, or beyond the interval) end
``INVALID``, then every cell is multiplied by ``scale``.

Penalties: constant or adaptive P2 (``kernels.sgm``'s modes 0 and 1); MC-CNN's edges keep the
row blocks. Layout: volumes (rows, W, K) float32 pixel-major as ``volume.BandedVolume``; a
path's previous pixel's L sits in a buffer padded with two ``INVALID`` cells on each side, so the
cells near the interval's ends need no branch.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from service.pipeline.kernels import INVALID as INV
from service.pipeline.kernels import INVALID_THRESHOLD as THRESHOLD
from service.pipeline.kernels.sgm import _adaptive, _params

#: ``INVALID`` cells on each side of a pixel's L in the scans' buffers
PAD = 2


@njit(cache=True, nogil=True, inline="always")
def _pixel(
    c: np.ndarray,
    ci: int,
    n: int,
    prev: np.ndarray,
    pi: int,
    np_: int,
    delta: int,
    m: np.float32,
    p1: np.float32,
    p2: np.float32,
    out: np.ndarray,
    oi: int,
) -> np.float32:  # pragma: no cover - compiled
    """One pixel of one path: ``out[oi + PAD + j]`` for its ``n`` cells from its costs
    ``c[ci + j]`` and the previous pixel's padded L at ``prev[pi]`` (``np_`` cells, its interval
    starting ``delta`` cells below this one's, its minimum ``m``); the pads of ``out`` set.
    Returns this pixel's minimum. Flat arrays and indices: no view is made per pixel."""
    # a neighbour's index clamped into the previous pixel's padded cells: outside its interval,
    # an INVALID pad
    top = pi + PAD + np_ + 1
    mp = m + p2
    base = pi + PAD + delta
    o = oi + PAD
    mn = INV  # the pixel's minimum, in cell order (every L is at most INV)
    for j in range(n):
        r = base + j
        a = prev[min(max(r - 1, pi), top)]
        b = prev[min(max(r + 1, pi), top)]
        v = min(a, b) + p1
        v = min(v, prev[min(max(r, pi), top)])
        v = min(v, mp)
        v = (v - m) + c[ci + j]
        out[o + j] = v
        mn = min(mn, v)
    _pads(out, oi, n)
    return mn


@njit(cache=True, nogil=True, inline="always")
def _fresh(c: np.ndarray, ci: int, n: int, out: np.ndarray, oi: int) -> np.float32:  # pragma: no cover - compiled
    """A path's first pixel: L = C (as 0 + C); the pads set. Returns its minimum."""
    mn = INV
    for j in range(n):
        v = np.float32(0.0) + c[ci + j]
        out[oi + PAD + j] = v
        mn = min(mn, v)
    _pads(out, oi, n)
    return mn


@njit(cache=True, nogil=True, inline="always")
def _pads(out: np.ndarray, oi: int, n: int) -> None:  # pragma: no cover - compiled
    out[oi] = INV
    out[oi + 1] = INV
    out[oi + PAD + n] = INV
    out[oi + PAD + n + 1] = INV


@njit(cache=True, nogil=True)
def vertical(
    cost: np.ndarray,
    offset: np.ndarray,
    width: np.ndarray,
    sums: np.ndarray,
    row0: int,
    step: int,
    shifts: np.ndarray,
    pen: tuple,
    enter: np.ndarray,
    enter_offset: int,
    fresh: bool,
    first: bool,
) -> None:  # pragma: no cover - compiled
    """The vertical paths ``shifts`` (previous pixel (y - step, x - shift)) of rows ``cost``
    (image rows ``row0 + y``), row after row in scan order: per cell, their L summed in order
    and added into ``sums`` (``first``: written as 0 + that). ``enter`` ((npath, Ke, W), the
    row-block state ``sgm.PathState`` of the image row before the first one reached, on band
    ``enter_offset``) unless ``fresh`` (the paths start at the first row). ``pen``:
    ``kernels.sgm._params``' tuple; its guide is the whole level."""
    mode, p1, p2, alpha, beta, gamma, tau, lut1, lut2, guide, other = pen
    nrow, w, k = cost.shape
    npath = shifts.shape[0]
    ke = enter.shape[1]
    # a row's L of one path: each pixel's cells and pads one after the other (a compact row
    # stays in cache where one on the whole band would not)
    cap = w * (max(k, ke) + 2 * PAD)
    c = cost.reshape(nrow * w * k)
    s_ = sums.reshape(nrow * w * k)
    prev = np.full(npath * cap, INV, np.float32)
    cur = np.full(npath * cap, INV, np.float32)
    mprev = np.full((npath, w), INV, np.float32)
    mcur = np.empty((npath, w), np.float32)
    poff = np.full(w, enter_offset, np.int64)
    pwid = np.full(w, ke, np.int64)
    pstart = np.arange(w) * (ke + 2 * PAD)
    cstart = np.empty(w, np.int64)
    if not fresh:
        for q in range(npath):
            for x in range(w):
                m = INV
                for j in range(ke):
                    v = enter[q, j, x]
                    prev[q * cap + pstart[x] + PAD + j] = v
                    m = min(m, v)
                mprev[q, x] = m
    for s in range(nrow):
        y = s if step > 0 else nrow - 1 - s
        i = row0 + y
        start = fresh and s == 0
        row = y * w * k
        at = 0
        for x in range(w):
            cstart[x] = at
            at += width[y, x] + 2 * PAD
        for x in range(w):
            n = width[y, x]
            ci = row + x * k
            for q in range(npath):
                xp = x - shifts[q]
                oi = q * cap + cstart[x]
                if start or xp < 0 or xp >= w:
                    mcur[q, x] = _fresh(c, ci, n, cur, oi)
                else:
                    jump = p2
                    if mode == 1:
                        jump = _adaptive(alpha, beta, gamma, p1, guide[i, x], guide[i - step, xp])
                    pi = q * cap + pstart[xp]
                    delta = offset[y, x] - poff[xp]
                    mcur[q, x] = _pixel(c, ci, n, prev, pi, pwid[xp], delta, mprev[q, xp], p1, jump, cur, oi)
            o = cstart[x] + PAD
            for j in range(n):
                v = cur[o + j]
                for q in range(1, npath):
                    v = v + cur[q * cap + o + j]
                s_[ci + j] = (np.float32(0.0) + v) if first else (s_[ci + j] + v)
        for x in range(w):
            poff[x] = offset[y, x]
            pwid[x] = width[y, x]
            pstart[x] = cstart[x]
        prev, cur = cur, prev
        mprev, mcur = mcur, mprev


@njit(cache=True, parallel=True, nogil=True)
def horizontal(
    cost: np.ndarray,
    offset: np.ndarray,
    width: np.ndarray,
    sums: np.ndarray,
    row0: int,
    steps: np.ndarray,
    pen: tuple,
    scale: np.float32,
) -> None:  # pragma: no cover - compiled
    """The horizontal paths ``steps`` (previous pixel (y, x - step)) of every row, parallel over
    rows: their L summed apart ((0 + L0) + L1) and added into ``sums``; then every cell that is
    no candidate (cost at or above the threshold, or beyond its pixel's interval) set to
    ``INVALID``, and every cell multiplied by ``scale``."""
    mode, p1, p2, alpha, beta, gamma, tau, lut1, lut2, guide, other = pen
    nrow, w, k = cost.shape
    c = cost.reshape(nrow * w * k)
    s_ = sums.reshape(nrow * w * k)
    kb = k + 2 * PAD
    for y in prange(nrow):
        i = row0 + y
        row = y * w * k
        acc = np.zeros(w * k, np.float32)
        buf = np.full(2 * kb, INV, np.float32)
        for s in range(steps.shape[0]):
            st = steps[s]
            m = INV
            a, b = 0, kb
            for u in range(w):
                x = u if st > 0 else w - 1 - u
                n = width[y, x]
                if u == 0:
                    m = _fresh(c, row + x * k, n, buf, b)
                else:
                    xp = x - st
                    jump = p2
                    if mode == 1:
                        jump = _adaptive(alpha, beta, gamma, p1, guide[i, x], guide[i, xp])
                    m = _pixel(
                        c, row + x * k, n, buf, a, width[y, xp], offset[y, x] - offset[y, xp], m, p1, jump, buf, b
                    )
                ai = x * k
                for j in range(n):
                    acc[ai + j] = acc[ai + j] + buf[b + PAD + j]
                a, b = b, a
        for x in range(w):
            n = width[y, x]
            ci = row + x * k
            ai = x * k
            for j in range(n):
                v = INV if c[ci + j] >= THRESHOLD else s_[ci + j] + acc[ai + j]
                s_[ci + j] = v * scale
            for j in range(n, k):
                s_[ci + j] = INV * scale


@njit(cache=True, parallel=True, nogil=True)
def finish(cost: np.ndarray, width: np.ndarray, sums: np.ndarray, scale: np.float32) -> None:  # pragma: no cover
    """Without horizontal paths: ``horizontal``'s last step alone."""
    nrow, w, k = cost.shape
    for y in prange(nrow):
        for x in range(w):
            n = width[y, x]
            for j in range(n):
                v = INV if cost[y, x, j] >= THRESHOLD else sums[y, x, j]
                sums[y, x, j] = v * scale
            for j in range(n, k):
                sums[y, x, j] = INV * scale


def widths(offset: np.ndarray, hi: np.ndarray, band: int) -> np.ndarray:
    """Cells of each pixel's interval [offset, hi] on a band of ``band`` (0 where empty), int32."""
    return np.clip(hi.astype(np.int64) - offset + 1, 0, band).astype(np.int32)


def aggregate(volume, hi: np.ndarray, penalties, guide, row0: int, groups, enter, scale: float) -> np.ndarray:
    """``sgm.aggregate_banded`` with these kernels: the sums (rows, W, K) float32 of ``groups``
    (``sgm._scan_groups``) times ``scale``; ``enter[step]``: a ``PathState`` or absent."""
    cost = np.ascontiguousarray(volume.cost)
    offset = np.ascontiguousarray(volume.offset, np.int32)
    width = widths(offset, hi, cost.shape[2])
    params = _params(penalties, guide, None)
    sums = np.empty_like(cost)
    first = True
    empty = np.full((1, 1, cost.shape[1]), INV, np.float32)
    for t, step, shifts in groups:
        if t:
            continue
        state = (enter or {}).get(step)
        values = empty if state is None else np.ascontiguousarray(state.values)
        vertical(
            cost,
            offset,
            width,
            sums,
            row0,
            step,
            np.asarray(shifts, np.int64),
            params,
            values,
            0 if state is None else state.offset,
            state is None,
            first,
        )
        first = False
    if first:
        sums.fill(0.0)
    steps = np.asarray([step for t, step, _ in groups if t], np.int64)
    if steps.size:
        horizontal(cost, offset, width, sums, row0, steps, params, np.float32(scale))
    else:
        finish(cost, width, sums, np.float32(scale))
    return sums
