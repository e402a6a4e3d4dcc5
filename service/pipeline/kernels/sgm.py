"""SGM path scans compiled with numba: the same recurrence, cells and float32 operations, in the
same order, as ``service.pipeline.sgm`` (the reference), so that the sums are bit for bit equal.

Per cell of a path r, with m the minimum of the previous pixel's L over its band:
``L = min(min(L[d - 1], L[d + 1]) + P1, L[d], m + P2) - m + C``, where L[.] outside the previous
pixel's band, and every L of a previous pixel outside the image, is ``INVALID``; a path starts
(L = C) at the image border. ``mode`` picks the penalties: 0 constant, 1 adaptive P2 (Pandora's
inverse gradient on the guide), 2 MC-CNN's edges on both images (a table ``lut1``, ``lut2``
indexed by the left step + the right step, + 3 on the straight vertical path).

Vertical scans run row after row, each row parallel over column chunks; horizontal scans run
whole rows, parallel over the rows of a block. Units: disparities in pixels of the level, costs
in the cost's units; blocks are (rows, K, W) disparity-major as ``volume.RowBlock``.
"""

from __future__ import annotations

import numpy as np
from numba import get_num_threads, njit, prange

from service.pipeline.kernels import INVALID as INV
from service.pipeline.kernels import INVALID_THRESHOLD as THRESHOLD

#: fewest columns per parallel task of a vertical row
CHUNK = 64


@njit(cache=True, parallel=True, nogil=True)
def probe(n: int) -> float:  # pragma: no cover - compiled
    """A parallel sum: starts the threading layer (``kernels.numba_status``)."""
    s = 0.0
    for i in prange(n):
        s += i
    return s


@njit(cache=True, nogil=True, inline="always")
def _step(a: np.ndarray, i: int, b: np.ndarray, j: int, tau: np.float32) -> int:  # pragma: no cover
    """1 where |a[i] - b[j]| >= tau (both inside their rows), else 0: a grey step along a path."""
    if i < 0 or i >= a.shape[0] or j < 0 or j >= b.shape[0]:
        return 0
    return 1 if abs(a[i] - b[j]) >= tau else 0


@njit(cache=True, nogil=True, inline="always")
def _adaptive(alpha, beta, gamma, p1, g, gp) -> np.float32:  # pragma: no cover - compiled
    """The adaptive P2 (mode 1) of a step from a pixel of grey ``gp`` to one of grey ``g``."""
    return max(alpha / (abs(g - gp) + beta) + gamma, p1)


@njit(cache=True, parallel=True, nogil=True)
def vertical(
    cost: np.ndarray,
    sums: np.ndarray,
    rows: np.ndarray,
    row0: int,
    offset: int,
    state: np.ndarray,
    state_offset: int,
    fresh: bool,
    step: int,
    shift: int,
    pen: tuple,
    threads: int,
) -> np.ndarray:  # pragma: no cover - compiled
    """The vertical path ``shift`` (previous pixel (y - step, x - shift)) of one row block over
    its rows ``rows`` (block-relative, in scan order), entering with ``state`` ((1, Kp, W), the
    L of image row ``row0 + rows[0] - step`` on band ``state_offset``; ``fresh``: the path starts
    at ``rows[0]``); the L of each row added into ``sums`` (the block's shape, or empty: no
    sums) in the same loop that computes it, and its minimum over the band kept beside. ``pen``
    is ``_params``' tuple, whose guide and other images are the whole level (H, W) (``row0``: the
    block's first image row). Returns the state at the last row, (1, K, W). ``threads``: the
    launching thread's numba threads, one column chunk each."""
    mode, p1, p2, alpha, beta, gamma, tau, lut1, lut2, guide, other = pen
    k = cost.shape[1]
    w = cost.shape[2]
    kp = state.shape[1]
    add = sums.shape[0] > 0
    delta = offset - state_offset
    t = shift
    inf = np.float32(np.inf)
    mprev = np.full(w, INV, np.float32)
    if not fresh:
        for j in range(kp):
            for x in range(w):
                mprev[x] = min(mprev[x], state[0, j, x])
    mcur = np.empty(w, np.float32)
    invrow = np.full(w, INV, np.float32)
    # one chunk of columns per thread (at least CHUNK wide): each cell loop is a long run
    chunk = max(CHUNK, (w + threads - 1) // threads)
    nchunk = (w + chunk - 1) // chunk
    pen2 = np.empty((nchunk, chunk), np.float32)
    e1a = np.empty((nchunk, chunk), np.float32)
    e1b = np.empty_like(e1a)
    e2a = np.empty_like(e1a)
    e2b = np.empty_like(e1a)
    # where no sums are kept, each row's sums go to a scratch row of each chunk
    scratch = np.empty((nchunk, chunk), np.float32)
    # the other image's steps at the right pixels x - d: index x - j + k - 1
    right = np.zeros(w + k - 1, np.int8)
    bufs = (np.empty((1, k, w), np.float32), np.empty((1, k, w), np.float32))
    prev = state
    for n in range(rows.shape[0]):
        r = rows[n]
        i = row0 + r
        ip = i - step
        cur = bufs[n % 2]
        start = fresh and n == 0
        if mode == 2 and not start:
            for a in range(-(offset + k - 1), w - offset):
                right[a + offset + k - 1] = _step(other[i], a, other[ip], a - t, tau)
        for c in prange(nchunk):
            x0 = c * chunk
            x1 = min(w, x0 + chunk)
            pc = pen2[c]
            if not start:
                if mode == 1:
                    for x in range(x0, x1):
                        g = np.float32(0.0)
                        if 0 <= x - t < w:
                            g = guide[ip, x - t]
                        pc[x - x0] = _adaptive(alpha, beta, gamma, p1, guide[i, x], g)
                elif mode == 2:
                    vert = 3 if t == 0 else 0
                    for x in range(x0, x1):
                        e = _step(guide[i], x, guide[ip], x - t, tau) + vert
                        e1a[c, x - x0] = lut1[e]
                        e1b[c, x - x0] = lut1[e + 1]
                        e2a[c, x - x0] = lut2[e]
                        e2b[c, x - x0] = lut2[e + 1]
                else:
                    for x in range(x0, x1):
                        pc[x - x0] = p2
            mc = mcur[x0:x1]
            for x in range(x1 - x0):
                mc[x] = inf
            # pixels whose previous one lies inside the image
            a0 = max(x0, t)
            a1 = min(x1, w + t)
            if start or a0 >= a1:
                a0 = x1
                a1 = x1
            nx = a1 - a0
            vm = mprev[a0 - t : a1 - t]
            for j in range(k):
                jp = j + delta
                cj = cost[r, j]
                out = cur[0, j]
                s = sums[r, j, x0:x1] if add else scratch[c, : x1 - x0]
                # a path's first pixels (L = C, as 0 + C): before and after those with a previous
                for x in range(x0, a0):
                    v = np.float32(0.0) + cj[x]
                    out[x] = v
                    mc[x - x0] = min(mc[x - x0], v)
                    s[x - x0] = s[x - x0] + v
                for x in range(a1, x1):
                    v = np.float32(0.0) + cj[x]
                    out[x] = v
                    mc[x - x0] = min(mc[x - x0], v)
                    s[x - x0] = s[x - x0] + v
                ra = prev[0, jp - 1] if 0 <= jp - 1 < kp else invrow
                rb = prev[0, jp + 1] if 0 <= jp + 1 < kp else invrow
                rc = prev[0, jp] if 0 <= jp < kp else invrow
                # views from the first pixel on, so that the loop indices start at 0 (vectorised)
                va = ra[a0 - t : a1 - t]
                vb = rb[a0 - t : a1 - t]
                vc = rc[a0 - t : a1 - t]
                vo = out[a0:a1]
                vcj = cj[a0:a1]
                vmc = mc[a0 - x0 : a1 - x0]
                vs = s[a0 - x0 : a1 - x0]
                if mode == 2:
                    # the table's two entries a pixel can take: right step or not
                    f1 = e1a[c, a0 - x0 : a1 - x0]
                    g1 = e1b[c, a0 - x0 : a1 - x0]
                    f2 = e2a[c, a0 - x0 : a1 - x0]
                    g2 = e2b[c, a0 - x0 : a1 - x0]
                    vr = right[a0 - j + k - 1 : a1 - j + k - 1]
                    for u in range(nx):
                        flat = vr[u] == 0
                        m = vm[u]
                        v = min(va[u], vb[u]) + (f1[u] if flat else g1[u])
                        v = min(v, vc[u])
                        v = min(v, m + (f2[u] if flat else g2[u]))
                        v = (v - m) + vcj[u]
                        vo[u] = v
                        vmc[u] = min(vmc[u], v)
                        vs[u] = vs[u] + v
                else:
                    vp = pc[a0 - x0 : a1 - x0]
                    for u in range(nx):
                        m = vm[u]
                        v = min(va[u], vb[u]) + p1
                        v = min(v, vc[u])
                        v = min(v, m + vp[u])
                        v = (v - m) + vcj[u]
                        vo[u] = v
                        vmc[u] = min(vmc[u], v)
                        vs[u] = vs[u] + v
        prev = cur
        mprev, mcur = mcur, mprev
        kp = k
        delta = 0
    return prev


@njit(cache=True, parallel=True, nogil=True)
def horizontal(
    cost: np.ndarray,
    sums: np.ndarray,
    row0: int,
    offset: int,
    steps: np.ndarray,
    pen: tuple,
) -> None:  # pragma: no cover - compiled
    """The horizontal paths ``steps`` (previous pixel (y, x - step)) of one row block, each row on
    the block's band: their L summed in order per cell and added into ``sums``; then every
    non-candidate cell (cost at or above the threshold) of ``sums`` set to ``INV``, as the
    reference ends its aggregation. Cells are indexed, not sliced, in the per-pixel loops: a
    row's band is short (tens of cells), so a view per pixel would cost as much as its cells."""
    mode, p1, p2, alpha, beta, gamma, tau, lut1, lut2, guide, other = pen
    nrow = cost.shape[0]
    k = cost.shape[1]
    w = cost.shape[2]
    for r in prange(nrow):
        i = row0 + r
        ct = np.empty((w, k), np.float32)
        for j in range(k):
            for x in range(w):
                ct[x, j] = cost[r, j, x]
        acc = np.zeros((w, k), np.float32)
        # L of the previous and current pixel at cells 1 .. k; cells 0 and k + 1 stay INV
        prev = np.empty(k + 2, np.float32)
        cur = np.empty(k + 2, np.float32)
        # the other image's steps at the right pixels x - d, reversed: index w - 1 - x + j
        right = np.zeros(w + k - 1, np.int8)
        g = guide[i] if mode != 0 else guide[0:0].ravel()
        for s in range(steps.shape[0]):
            st = steps[s]
            if mode == 2:
                for a in range(-(offset + k - 1), w - offset):
                    right[w - 1 - offset - a] = _step(other[i], a, other[i], a - st, tau)
            xs = 0 if st > 0 else w - 1
            prev[0] = INV
            prev[k + 1] = INV
            cur[0] = INV
            cur[k + 1] = INV
            m = INV
            for n in range(w):
                x = xs + n * st
                if n == 0:
                    for j in range(k):
                        cur[j + 1] = np.float32(0.0) + ct[x, j]
                elif mode == 2:
                    lft = _step(g, x, g, x - st, tau)
                    l1a, l1b, l2a, l2b = lut1[lft], lut1[lft + 1], lut2[lft], lut2[lft + 1]
                    base = w - 1 - x
                    for j in range(k):
                        flat = right[base + j] == 0
                        v = min(prev[j], prev[j + 2]) + (l1a if flat else l1b)
                        v = min(v, prev[j + 1])
                        v = min(v, m + (l2a if flat else l2b))
                        cur[j + 1] = (v - m) + ct[x, j]
                else:
                    jump = p2
                    if mode == 1:
                        jump = _adaptive(alpha, beta, gamma, p1, g[x], g[x - st])
                    mj = m + jump
                    for j in range(k):
                        v = min(prev[j], prev[j + 2]) + p1
                        v = min(v, prev[j + 1])
                        v = min(v, mj)
                        cur[j + 1] = (v - m) + ct[x, j]
                m = cur[1]
                for j in range(2, k + 1):
                    m = min(m, cur[j])
                for j in range(k):
                    acc[x, j] = acc[x, j] + cur[j + 1]
                prev, cur = cur, prev
        for j in range(k):
            for x in range(w):
                if cost[r, j, x] >= THRESHOLD:
                    sums[r, j, x] = INV
                else:
                    sums[r, j, x] = sums[r, j, x] + acc[x, j]


# --- the drivers: ``sgm.aggregate_blocks`` and ``sgm.vertical_states`` with these kernels ---


def _params(pen, guide: np.ndarray | None, other: np.ndarray | None) -> tuple:
    """The kernels' ``pen`` tuple (mode, p1, p2, alpha, beta, gamma, tau, lut1, lut2, guide,
    other) from ``sgm.Penalties`` (the reference's float32 values and
    tables) and the guide and other images as contiguous float32 (empty where absent)."""
    f32 = np.float32
    mode = 2 if pen.edges else 1 if pen.adaptive else 0
    div = np.array([1.0, pen.q1, pen.q1 * pen.q2], np.float64)
    lut1 = np.concatenate([pen.p1 / div, pen.p1 / div / pen.vertical]).astype(f32)
    lut2 = np.concatenate([pen.p2 / div, pen.p2 / div]).astype(f32)
    empty = np.empty((0, 0), f32)
    g = np.ascontiguousarray(guide) if guide is not None else empty
    o = np.ascontiguousarray(other) if other is not None and pen.edges else empty
    scalars = (f32(pen.p1), f32(pen.p2), f32(pen.alpha), f32(pen.beta), f32(pen.gamma), f32(pen.tau))
    return (mode, *scalars, lut1, lut2, g, o)


def runs(guide: np.ndarray | None, other: np.ndarray | None) -> bool:
    """Whether these kernels take the images: float32 or absent (the reference computes in the
    images' own precision)."""
    return all(a is None or a.dtype == np.float32 for a in (guide, other))


def _entry(enter, npath: int, w: int) -> tuple[list[np.ndarray], int, bool]:
    """Each path's entering state (1, Kp, W), its band offset and whether the paths start fresh."""
    if enter is None:
        return [np.full((1, 1, w), INV, np.float32) for _ in range(npath)], 0, True
    values = np.ascontiguousarray(enter.values)
    return [np.ascontiguousarray(values[q : q + 1]) for q in range(npath)], enter.offset, False


def _segments(rb, row0: int, step: int, keep) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """A block's rows in scan order, cut after each kept row (the state there is a kernel's
    result): (rows, [(start, stop)] into them)."""
    rows = np.arange(rb.r1 - rb.r0) if step > 0 else np.arange(rb.r1 - rb.r0 - 1, -1, -1)
    cuts = [n + 1 for n, r in enumerate(rows) if row0 + rb.r0 + r in keep]
    return rows, [(a, z) for a, z in zip([0, *cuts], [*cuts, len(rows)]) if a < z]


def _path_block(rb, cost, acc, row0, step, keep, shift, params, threads, state, state_offset, fresh, kept):
    """One path (``shift``, px) over one block: its L added into ``acc``; its state after
    each kept row into ``kept[row]`` as (values, offset). Returns the state, its band offset and
    False (the path no longer starts fresh)."""
    rows, segments = _segments(rb, row0, step, keep)
    for a, z in segments:
        state = vertical(
            cost, acc, rows[a:z], row0 + rb.r0, rb.offset, state, state_offset, fresh, step, shift, params, threads
        )
        state_offset, fresh = rb.offset, False
        last = row0 + rb.r0 + int(rows[z - 1])
        if last in keep:
            kept[last] = (state, rb.offset)
    return state, state_offset, fresh


def _scan_vertical(blocks, sums, params, row0: int, step: int, shifts, enter, keep, kept_out) -> None:
    """One vertical scan (``step`` +1 down, -1 up) over the row blocks, entering with ``enter``
    (a ``PathState`` or None); the states after the image rows ``keep`` into ``kept_out[row]``
    as (values, offset).

    Each path is scanned on its own (a row's L of one path stays in cache where those of three
    would not), adding into the block's accumulator in the reference's order, which is then added
    to the block's sums: ((L0 + L1) + L2), then sums + that, cell by cell. With one thread the
    paths run in turn, block by block. With more, the paths run in threads of one kernel thread
    each, pipelined: path q takes a block once path q - 1 has added it, so no kernel launches a
    parallel region per row (whose barrier stalls on a busy machine); a single path is cut into
    column chunks, one per thread."""
    sh = np.asarray(shifts, np.int64)
    order = list(range(len(blocks))) if step > 0 else list(range(len(blocks) - 1, -1, -1))
    threads = get_num_threads()
    kept: list[dict[int, tuple[np.ndarray, int]]] = [{} for _ in sh]
    if threads == 1 or len(sh) == 1:
        entry, entry_offset, entry_fresh = _entry(enter, len(sh), blocks[0].cost.shape[2])
        paths = [(state, entry_offset, entry_fresh) for state in entry]
        for b in order:
            rb = blocks[b]
            cost = np.ascontiguousarray(rb.cost)
            acc = np.zeros_like(cost) if sums is not None else _NO_SUMS
            for q in range(len(sh)):
                paths[q] = _path_block(rb, cost, acc, row0, step, keep, int(sh[q]), params, threads, *paths[q], kept[q])
            if sums is not None:
                sums[b] += acc
    else:
        _pipelined(blocks, sums, params, row0, step, sh, enter, keep, kept, order, min(threads, len(sh)))
    for row in kept[0]:
        kept_out[row] = (np.concatenate([k[row][0] for k in kept]), kept[0][row][1])


#: the accumulator of a scan run for its states only (no sums)
_NO_SUMS = np.empty((0, 0, 0), np.float32)


def _pipelined(blocks, sums, params, row0, step, sh, enter, keep, kept, order, workers: int) -> None:
    """``_scan_vertical``'s paths in ``workers`` threads, path q one block behind path q - 1;
    path q's kept states into ``kept[q]``."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    import numba

    npath = len(sh)
    entry, entry_offset, entry_fresh = _entry(enter, npath, blocks[0].cost.shape[2])
    done = [[threading.Event() for _ in order] for _ in range(npath)]
    failed = threading.Event()
    accs: dict[int, np.ndarray] = {}

    def path(q: int) -> None:
        numba.set_num_threads(1)  # this thread's launches: one kernel thread, no barrier
        here = (entry[q], entry_offset, entry_fresh)
        try:
            for i, b in enumerate(order):
                if q > 0:
                    done[q - 1][i].wait()
                    if failed.is_set():
                        return
                rb = blocks[b]
                cost = np.ascontiguousarray(rb.cost)
                if q == 0:
                    accs[b] = np.zeros_like(cost) if sums is not None else _NO_SUMS
                acc = accs[b]
                here = _path_block(rb, cost, acc, row0, step, keep, int(sh[q]), params, 1, *here, kept[q])
                if q == npath - 1:
                    if sums is not None:
                        sums[b] += acc
                    del accs[b]
                done[q][i].set()
        except BaseException:
            failed.set()
            for event in done[q]:
                event.set()
            raise

    with ThreadPoolExecutor(workers, thread_name_prefix="deepsim-sgm") as pool:
        for job in [pool.submit(path, q) for q in range(npath)]:
            job.result()


def aggregate_blocks(blocks, penalties, guide, other, row0, groups, enter, keep):
    """``sgm.aggregate_blocks`` (its arguments, checked there; ``groups``: its scan groups) with
    the compiled scans: each block's sums, and the kept states by (step, row) as (values, offset)."""
    params = _params(penalties, guide, other)
    sums = [np.zeros_like(rb.cost) for rb in blocks]
    kept: dict[tuple[int, int], tuple[np.ndarray, int]] = {}
    for t, step, shifts in groups:
        if t:
            continue
        got: dict[int, tuple[np.ndarray, int]] = {}
        _scan_vertical(
            blocks, sums, params, row0, step, shifts, (enter or {}).get(step), (keep or {}).get(step, set()), got
        )
        kept.update({(step, r): v for r, v in got.items()})
    steps = np.asarray([step for t, step, _ in groups if t], np.int64)
    for rb, s in zip(blocks, sums):
        if steps.size:
            horizontal(np.ascontiguousarray(rb.cost), s, row0 + rb.r0, rb.offset, steps, params)
        else:
            s[rb.cost >= THRESHOLD] = INV
    return sums, kept


def vertical_states(blocks, penalties, guide, other, row0, step, shifts, enter, keep):
    """``sgm.vertical_states`` (``shifts``: its scan's paths) with the compiled scan: the states
    at the rows ``keep`` as (values, offset)."""
    got: dict[int, tuple[np.ndarray, int]] = {}
    _scan_vertical(blocks, None, _params(penalties, guide, other), row0, step, shifts, enter, keep, got)
    return got
