"""SGM's scan in NumPy, the reference (``service.pipeline.kernels`` holds the compiled one): the
recurrence of ``service.pipeline.sgm`` advanced one row (or column) at a time over slabs of row
blocks, with the paths that share a scan order stacked."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from service.pipeline.volume import INVALID, ROW_BLOCK

if TYPE_CHECKING:
    from service.pipeline.sgm import Penalties


@dataclass(frozen=True)
class PathState:
    """The state of one vertical scan's paths at an image row: their L at that row, (npath, K, W)
    float32 on the band of the row's block (disparity ``offset + j`` at cell j). A scan that
    enters a row strip with the state of the row before it continues exactly as one scan over
    the whole level would (``aggregate_blocks``' ``enter``)."""

    values: np.ndarray
    offset: int


@dataclass
class BlockSums:
    """SGM sums of image rows [r0, r1) on one band for the whole block: ``sums`` (rows, K_b, W),
    disparity-major, cell (y, j, x) for disparity ``offset + j`` (pixels); INVALID where no
    candidate is."""

    r0: int
    r1: int
    offset: int
    sums: np.ndarray


#: the horizontal paths' cost model for choosing their row groups: seconds per scan step (Python
#: and NumPy call overhead) and per cell of a step (``python -m benchmarks.sgm_throughput``)
STEP_SECONDS = 100e-6
CELL_SECONDS = 2e-9


def dense_offset(pairs: list[tuple[BlockSums, np.ndarray]], row0: int, n1: int) -> np.ndarray:
    """Every pixel's offset in its block's band (rows 0 .. row0 + the blocks' rows; 0 above row0):
    the edge penalties' lookups follow it."""
    per_row = np.repeat(np.array([b.offset for b, _ in pairs], np.int32), [b.r1 - b.r0 for b, _ in pairs])
    per_row = np.concatenate([np.zeros(row0, np.int32), per_row])
    return np.broadcast_to(per_row[:, None], (len(per_row), n1))


def vertical_edges(pairs, other: np.ndarray | None, row0: int, step: int, penalties: Penalties):
    """``scan``'s ``edges_for`` on a vertical scan: the other image's edges for a band of kb."""
    if other is None or not penalties.edges:
        return lambda kb: None
    dense = dense_offset(pairs, row0, pairs[0][1].shape[2])
    return lambda kb: OtherEdges(other, dense, kb, step, False, penalties.tau)


class RowSlabs:
    """A block's rows as the downward and upward paths read them: (K_b, W) costs and sums."""

    def __init__(self, r0: int, r1: int, offset: int, cost: np.ndarray, sums: np.ndarray | None) -> None:
        self.r0, self.r1, self.offset, self._cost, self._sums = r0, r1, offset, cost, sums
        self.k = cost.shape[1]

    def cost(self, i: int) -> np.ndarray:
        return self._cost[i - self.r0]

    def add(self, i: int, part: np.ndarray) -> None:
        if self._sums is not None:  # None: a scan run only for its states (vertical_states)
            self._sums[i - self.r0] += part


class ColumnSlabs:
    """A group of blocks as the horizontal paths read them: one image column at a time, its
    (K_g, rows) costs and sums contiguous in a (W, K_g, rows) copy of the group, made once for
    both horizontal scans; the sums are then added to the blocks."""

    #: columns per piece of the transposing copies (a piece's pages stay cached)
    tile = 64

    def __init__(self, group: list[tuple[BlockSums, np.ndarray]], g0: int, g1: int, kg: int, width: int) -> None:
        self.r0, self.r1, self.offset, self.k = 0, width, 0, kg
        self.group, self.g0 = group, g0
        self._cost = np.full((width, kg, g1 - g0), INVALID, np.float32)
        for b, c in group:
            for x0 in range(0, width, self.tile):
                x1 = min(width, x0 + self.tile)
                self._cost[x0:x1, : c.shape[1], b.r0 - g0 : b.r1 - g0] = c[:, :, x0:x1].transpose(2, 1, 0)
        self._sums = np.zeros_like(self._cost)

    def cost(self, x: int) -> np.ndarray:
        return self._cost[x]

    def add(self, x: int, part: np.ndarray) -> None:
        self._sums[x] += part

    def add_to_blocks(self) -> None:
        for b, c in self.group:
            kb, width = c.shape[1], c.shape[2]
            for x0 in range(0, width, self.tile):
                x1 = min(width, x0 + self.tile)
                b.sums[:, :, x0:x1] += self._sums[x0:x1, :kb, b.r0 - self.g0 : b.r1 - self.g0].transpose(2, 1, 0)


def row_groups(bands: np.ndarray, width: int, cap: int) -> list[tuple[int, int, int]]:
    """The horizontal paths' row groups (whole blocks) for rows of ``bands`` candidates: one scan
    step per column and group costs call overhead, a wide band costs cells; the grouping with
    the least of both among those whose groups hold at most ``cap`` cells per column."""
    n0 = len(bands)
    best: list[tuple[int, int, int]] = []
    best_s = float("inf")
    rows = ROW_BLOCK * -(-n0 // ROW_BLOCK)
    while True:
        groups = [(r, min(n0, r + rows), int(bands[r : r + rows].max())) for r in range(0, n0, rows)]
        cells = [(b - a) * kb for a, b, kb in groups]
        seconds = width * (len(groups) * STEP_SECONDS + sum(cells) * CELL_SECONDS)
        if (max(cells) <= cap or rows <= ROW_BLOCK) and seconds < best_s:
            best, best_s = groups, seconds
        if rows <= ROW_BLOCK:
            return best
        rows = ROW_BLOCK * max(1, rows // (2 * ROW_BLOCK))


def grey_steps(img: np.ndarray, i: int, ip: int, shift: int, tau: float, scratch: np.ndarray, out: np.ndarray) -> None:
    """``out`` (n1,) = |img[i, j] - img[ip, j - shift]| >= tau: a grey step along a path between
    a row's pixels and the previous ones; a previous pixel outside the image makes no step."""
    shift_into(img[ip], shift, np.nan, scratch)
    np.subtract(img[i], scratch, out=scratch)
    with np.errstate(invalid="ignore"):  # NaN (before the image) compares False
        np.greater_equal(np.abs(scratch, out=scratch), tau, out=out, casting="unsafe")


class OtherEdges:
    """Where the other image has a grey step of at least ``tau`` along a scan, per cell of a row
    of the scan: D2(i, j, d) = |J(p - d) - J(p - r - d)| >= tau (uint8 0 or 1), laid out (K, n1);
    cells whose right pixel (or the one before it) lies outside the image count as flat. The
    steps are kept in zero-padded arrays, so that each row's cells are one ``np.take``, with the
    cells' indices cached while a row's offsets repeat (dense volumes)."""

    def __init__(self, other: np.ndarray, offset: np.ndarray, k: int, step: int, transposed: bool, tau: float) -> None:
        self.other, self.offset, self.k, self.step, self.transposed, self.tau = other, offset, k, step, transposed, tau
        n0, n1 = other.shape
        # a cell's right pixel lies within reach + k of the image (|offset| <= reach)
        self.pad = (int(np.abs(offset).max()) if offset.size else 0) + k + 1
        self._key: np.ndarray | None = None
        self._index = np.empty((k, n1), np.intp)
        if transposed:
            # the scan runs along x (axis 0): the step of J between x - step and x, per position x
            edge = np.zeros((n0 + 2 * self.pad, n1), np.uint8)
            a = np.arange(n0)
            prev = a - step
            have = (prev >= 0) & (prev < n0)
            edge[a[have] + self.pad] = np.abs(other[a[have]] - other[prev[have]]) >= tau
            self._flat = edge.ravel()
            self._rows = np.empty((k, n1), np.intp)
        else:
            self._row = np.zeros(n1 + 2 * self.pad, np.uint8)
            self._scratch = np.empty(n1, np.float32)
            # rows whose pixels share one offset (the row blocks' broadcast offsets): a row's
            # cells are then K slices of the padded steps, read through one window view
            self._row_offset = offset[:, 0] if offset.ndim == 2 and offset.strides[1] == 0 else None
            self._windows = sliding_window_view(self._row, n1)

    def _cell_index(self, i: int) -> np.ndarray:
        """Per cell (k, n1): the padded place of its right pixel, relative to the scan position
        (transposed) or absolute (rows); recomputed only when the row's offsets change."""
        off = self.offset[i]
        if self._key is None or not np.array_equal(off, self._key):
            n1 = off.shape[0]
            d = off[None, :].astype(np.intp) + np.arange(self.k, dtype=np.intp)[:, None]
            cols = np.arange(n1, dtype=np.intp)[None, :]
            self._index[...] = (self.pad - d) * n1 + cols if self.transposed else cols - d + self.pad
            self._key = off.copy()
        return self._index

    def at(self, i: int, shifts: list[int], out: np.ndarray) -> None:
        """``out`` (npath, k, n1) uint8 = D2 >= tau for row ``i`` of the scan, one path per shift."""
        if self.transposed:
            np.add(self._cell_index(i), i * self.other.shape[1], out=self._rows)
            np.take(self._flat, self._rows, out=out[0])
            return
        n1 = self.other.shape[1]
        core = self._row[self.pad : self.pad + n1]
        if self._row_offset is not None:
            # cell (j, x) sees the right pixel x - (offset + j): window pad - offset - j
            top = self.pad - int(self._row_offset[i])
            cells = self._windows[top - self.k + 1 : top + 1][::-1]
        else:
            index = self._cell_index(i)
        for q, t in enumerate(shifts):
            grey_steps(self.other, i, i - self.step, t, self.tau, self._scratch, core)
            if self._row_offset is not None:
                out[q] = cells
            else:
                np.take(self._row, index, out=out[q])


def shift_into(src: np.ndarray, shift: int, fill, dst: np.ndarray) -> None:
    """dst[..., j] = src[..., j - shift] along the last axis, ``fill`` where j - shift is outside."""
    if shift == 0:
        dst[...] = src
    elif shift > 0:
        dst[..., shift:] = src[..., :-shift]
        dst[..., :shift] = fill
    else:
        dst[..., :shift] = src[..., -shift:]
        dst[..., shift:] = fill


def scan(
    blocks: list,
    guide: np.ndarray | None,
    step: int,
    shifts: list[int],
    pen: Penalties,
    edges_for,
    enter: PathState | None = None,
    keep: set[int] | frozenset[int] = frozenset(),
) -> dict[int, PathState]:
    """Advance the paths of one scan order over axis 0, adding each L_r into the blocks' sums.

    ``blocks`` (``RowSlabs`` or ``ColumnSlabs``) split axis 0 into [r0, r1), each dense on its
    own band (``k`` cells from disparity ``offset``), read and summed one (k, n1) slab per scan
    position; the paths' state passes from one block to the next in scan order.
    ``edges_for(k)`` gives the other image's edges for a block's band, or None. ``enter``: the
    paths' state at the position before the first one (else the paths start there); returns
    the state at the positions of ``keep``."""
    f32 = np.float32
    npath = len(shifts)
    p1 = f32(pen.p1)
    n1 = blocks[0].cost(blocks[0].r0).shape[1]
    mprev = np.empty((npath, 1, n1), f32)
    malign = np.empty_like(mprev)
    p2 = np.empty((npath, 1, n1), f32)
    p2.fill(pen.p2)
    if pen.edges:
        left_edge = np.empty((npath, 1, n1), bool)
        div = np.array([1.0, pen.q1, pen.q1 * pen.q2], np.float64)
        lut1 = np.concatenate([pen.p1 / div, pen.p1 / div / pen.vertical]).astype(f32)
        lut2 = np.concatenate([pen.p2 / div, pen.p2 / div]).astype(f32)
    prev: np.ndarray | None = None if enter is None else enter.values
    prev_offset = 0 if enter is None else enter.offset
    first = enter is None
    kept: dict[int, PathState] = {}
    for block in blocks if step > 0 else blocks[::-1]:
        k = block.k
        edges = edges_for(k)
        carried, prev = prev, np.full((npath, k, n1), INVALID, f32)
        cur = np.empty_like(prev)
        # ext[:, j] holds the previous pixel's L at disparity offset + j - 1 (j = 0 .. K + 1)
        ext = np.full((npath, k + 2, n1), INVALID, f32)
        mid = ext[:, 1 : k + 1]
        tmp = np.empty_like(prev)
        if edges is not None:
            # per-cell penalties from a table: index = left step + right step (0, 1, 2), plus 3
            # on vertical paths (P1 further divided there)
            p1c = np.empty((npath, k, n1), f32)
            p2c = np.empty((npath, k, n1), f32)
            right_edge = np.empty((npath, k, n1), np.uint8)
            table = np.empty((npath, k, n1), np.uint8)
            vertical = np.array([t == 0 and not edges.transposed for t in shifts])
            # the left step plus 3 on vertical paths, per pixel, before the cells' sum
            vertical_index = (3 * vertical).astype(np.uint8)[:, None, None]
            left_index = np.empty((npath, 1, n1), np.uint8)
        for i in range(block.r0, block.r1) if step > 0 else range(block.r1 - 1, block.r0 - 1, -1):
            if first:
                # Paths start here: L = C, written as a step from an all-INVALID previous row.
                mprev.fill(INVALID)
            else:
                np.min(prev if carried is None else carried, axis=1, keepdims=True, out=mprev)
            for q, t in enumerate(shifts):
                shift_into(mprev[q], t, INVALID, malign[q])
            if carried is not None and not first:
                # the previous block's band: ext[:, j] = its L at index j - 1 + (offset - its offset),
                # the two border cells included (put back to INVALID on the next row)
                ext.fill(INVALID)
                delta = block.offset - prev_offset
                j0, j1 = max(0, 1 - delta), min(k + 2, carried.shape[1] + 1 - delta)
                for q, t in enumerate(shifts):
                    if j0 < j1:
                        shift_into(carried[q, j0 - 1 + delta : j1 - 1 + delta], t, INVALID, ext[q, j0:j1])
            else:
                ext[:, 0] = INVALID
                ext[:, k + 1] = INVALID
                for q, t in enumerate(shifts):
                    shift_into(prev[q], t, INVALID, mid[q])
            carried = None
            if pen.adaptive and not first:
                assert guide is not None  # checked by aggregate()
                ip = i - step
                for q, t in enumerate(shifts):
                    gp = p2[q, 0]
                    shift_into(guide[ip], t, 0, gp)
                    np.subtract(guide[i], gp, out=gp)
                    np.abs(gp, out=gp)
                    gp += f32(pen.beta)
                    np.divide(f32(pen.alpha), gp, out=gp)
                    gp += f32(pen.gamma)
                    np.maximum(gp, p1, out=gp)
            if edges is not None and not first:
                assert guide is not None  # checked by aggregate()
                ip = i - step
                for q, t in enumerate(shifts):
                    grey_steps(guide, i, ip, t, pen.tau, p2[q, 0], left_edge[q, 0])  # p2: scratch here
                edges.at(i, shifts, right_edge)
                np.add(left_edge, vertical_index, out=left_index)
                np.add(right_edge, left_index, out=table)
                np.take(lut1, table, out=p1c)
                np.take(lut2, table, out=p2c)
            pen1 = p1c if edges is not None and not first else p1
            pen2 = p2c if edges is not None and not first else p2
            # cur = min(L[d], L[d - 1] + P1, L[d + 1] + P1, m + P2) - m + C
            # min(a + P1, b + P1) is min(a, b) + P1 exactly (rounding is monotonic)
            np.minimum(ext[:, :k], ext[:, 2:], out=cur)
            np.add(cur, pen1, out=cur)
            np.minimum(cur, mid, out=cur)
            # m + P2: per pixel (npath, 1, n1), or per cell with edge penalties
            jump = mprev if pen2 is p2 else tmp
            np.add(malign, pen2, out=jump)
            np.minimum(cur, jump, out=cur)
            cur -= malign
            cur += block.cost(i)
            block.add(i, cur.sum(axis=0) if npath > 1 else cur[0])
            prev, cur = cur, prev
            first = False
            if i in keep:
                kept[i] = PathState(prev.copy(), block.offset)
        prev_offset = block.offset
    return kept
