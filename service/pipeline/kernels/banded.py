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
def _min_of(out: np.ndarray, o: int, n: int) -> np.float32:  # pragma: no cover - compiled
    """The minimum of INV and out[o .. o + n), over four running minima (the same value as one:
    L is never NaN, and never -0, so the order cannot show)."""
    m0, m1, m2, m3 = INV, INV, INV, INV
    u = np.uint64(o)
    end = np.uint64(o + n)
    four = np.uint64(4)
    while u + four <= end:
        m0 = min(m0, out[u])
        m1 = min(m1, out[u + np.uint64(1)])
        m2 = min(m2, out[u + np.uint64(2)])
        m3 = min(m3, out[u + np.uint64(3)])
        u += four
    while u < end:
        m0 = min(m0, out[u])
        u += np.uint64(1)
    return min(min(m0, m1), min(m2, m3))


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
    Returns this pixel's minimum. Flat arrays, no view per pixel; the cells whose three
    neighbours lie in the previous pixel's padded cells run on unsigned indices (numba checks a
    signed index for wraparound, which keeps LLVM from vectorising the loop); beyond them every
    neighbour is an INVALID pad, so their L takes the same operations on INVALID."""
    mp = m + p2
    base = pi + PAD + delta
    o = oi + PAD
    ja = min(max(0, -1 - delta), n)
    jz = max(min(n, np_ - delta + 1), ja)
    edge = min(min(min(INV, INV) + p1, INV), mp)
    for j in range(ja):
        out[o + j] = (edge - m) + c[ci + j]
    one = np.uint64(1)
    ub = np.uint64(base + ja)
    uo = np.uint64(o + ja)
    uc = np.uint64(ci + ja)
    for j in range(np.uint64(jz - ja)):
        r = ub + j
        v = min(prev[r - one], prev[r + one]) + p1
        v = min(v, prev[r])
        v = min(v, mp)
        out[uo + j] = (v - m) + c[uc + j]
    for j in range(jz, n):
        out[o + j] = (edge - m) + c[ci + j]
    _pads(out, oi, n)
    return _min_of(out, o, n)


@njit(cache=True, nogil=True, inline="always")
def _fresh(c: np.ndarray, ci: int, n: int, out: np.ndarray, oi: int) -> np.float32:  # pragma: no cover - compiled
    """A path's first pixel: L = C (as 0 + C); the pads set. Returns its minimum."""
    uo = np.uint64(oi + PAD)
    uc = np.uint64(ci)
    for j in range(np.uint64(n)):
        out[uo + j] = np.float32(0.0) + c[uc + j]
    _pads(out, oi, n)
    return _min_of(out, oi + PAD, n)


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
            # the paths' L summed in order, added into the sums (unsigned indices, and the three
            # paths of a diagonal group spelt out: no inner loop, so that the cells vectorise)
            uo = np.uint64(cstart[x] + PAD)
            uc = np.uint64(ci)
            nu = np.uint64(n)
            if npath == 3:
                u1 = uo + np.uint64(cap)
                u2 = uo + np.uint64(2 * cap)
                if first:
                    for j in range(nu):
                        s_[uc + j] = np.float32(0.0) + ((cur[uo + j] + cur[u1 + j]) + cur[u2 + j])
                else:
                    for j in range(nu):
                        s_[uc + j] = s_[uc + j] + ((cur[uo + j] + cur[u1 + j]) + cur[u2 + j])
            else:
                for j in range(nu):
                    v = cur[uo + j]
                    for q in range(1, npath):
                        v = v + cur[np.uint64(q * cap) + uo + j]
                    s_[uc + j] = (np.float32(0.0) + v) if first else (s_[uc + j] + v)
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
                ua = np.uint64(x * k)
                ub = np.uint64(b + PAD)
                for j in range(np.uint64(n)):
                    acc[ua + j] = acc[ua + j] + buf[ub + j]
                a, b = b, a
        for x in range(w):
            n = width[y, x]
            ci = np.uint64(row + x * k)
            ai = np.uint64(x * k)
            for j in range(np.uint64(n)):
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
