"""Semi-global matching (Hirschmueller 2008) on banded volumes with per-pixel offsets.

For each path direction r, L_r(p, d) = C(p, d) + min(L_r(p-r, d), L_r(p-r, d +- 1) + P1,
min_k L_r(p-r, k) + P2) - min_k L_r(p-r, k), where L_r(p-r, d) is +infinity when d is
outside the band of p-r and a path starts (L_r = C) at the image border. The result is
the sum of L_r over the directions, a volume with the same offsets as the input.

The scan is vectorised over whole rows (or columns): one Python step per row, with the
paths that share a scan order (the three downward ones, the three upward ones, then
left-to-right and right-to-left) stacked and advanced together.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from service.pipeline.volume import INVALID, BandedVolume

#: (dy, dx) of the previous pixel relative to the current one is (-dy, -dx).
DIRECTIONS_8 = ((0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1))
DIRECTIONS_4 = ((0, 1), (0, -1), (1, 0), (-1, 0))


@dataclass(frozen=True)
class Penalties:
    """SGM penalties, in cost units.

    ``p2`` is the fixed penalty for jumps over one disparity; with ``adaptive`` it becomes
    Pandora's inverse gradient form ``alpha / (|I(p) - I(p-r)| + beta) + gamma`` on the
    guide image's grey values (0..1 after normalisation), never below ``p1``.

    With ``edges`` (MC-CNN's form, Zbontar and LeCun 2016) both penalties depend on both images,
    per pixel and disparity: with D1 = |I(p) - I(p-r)| on the guide and D2 = |J(p-d) - J(p-r-d)|
    on the other image (``aggregate``'s ``other``), P1 and P2 are divided by ``q1`` where one of
    D1, D2 reaches ``tau`` and by ``q1 * q2`` where both do; P1 is further divided by
    ``vertical`` on the vertical paths. Exclusive with ``adaptive``.
    """

    p1: float = 0.1
    p2: float = 0.5
    adaptive: bool = False
    alpha: float = 0.05
    beta: float = 0.1
    gamma: float = 0.2
    edges: bool = False
    tau: float = 0.05
    q1: float = 2.0
    q2: float = 2.0
    vertical: float = 1.0

    def __post_init__(self) -> None:
        if self.adaptive and self.edges:
            raise ValueError("SGM penalties are either adaptive (left image) or edges (both images), not both")
        if self.edges and (self.q1 < 1 or self.q2 < 1 or self.vertical < 1 or self.tau < 0):
            raise ValueError("edge penalties need q1, q2, vertical >= 1 and tau >= 0")

    @classmethod
    def two_image_edges(
        cls, p1: float, p2: float, tau: float = 0.05, q1: float = 2.0, q2: float = 2.0, vertical: float = 1.0
    ) -> Penalties:
        """MC-CNN's penalties: ``p1``, ``p2`` in flat areas, divided across grey steps of at
        least ``tau`` in one image (``q1``) or both (``q1 * q2``)."""
        return cls(p1=p1, p2=p2, edges=True, tau=tau, q1=q1, q2=q2, vertical=vertical)

    @classmethod
    def edge_adaptive(cls, p1: float, p2: float, beta: float = 0.1, floor: float = 0.3) -> Penalties:
        """Adaptive P2 of scale ``p2``: ``p2 * beta / (|dI| + beta) + floor * p2``, so P2 is
        ``(1 + floor) p2`` in flat areas and falls towards ``floor * p2`` across edges; a smaller
        ``beta`` makes the fall sharper (grey steps of about ``beta`` already halve it)."""
        return cls(p1=p1, p2=p2, adaptive=True, alpha=round(p2 * beta, 9), beta=beta, gamma=round(floor * p2, 9))

    def with_p2(self, p2: float) -> Penalties:
        """These penalties at P2 scale ``p2``: the adaptive form's alpha and gamma scale with it,
        so its edge shape (beta, alpha / p2, gamma / p2) is kept."""
        k = p2 / self.p2 if self.p2 else 1.0
        return replace(self, p2=p2, alpha=round(self.alpha * k, 9), gamma=round(self.gamma * k, 9))


def _scan_groups(directions: tuple[tuple[int, int], ...]):
    """Group directions by scan order: (transposed, step, [secondary shifts])."""
    groups: dict[tuple[bool, int], list[int]] = {}
    for dy, dx in directions:
        if dy == 0:
            key, shift = (True, dx), 0
        else:
            key, shift = (False, dy), dx
        groups.setdefault(key, []).append(shift)
    return [(t, s, shifts) for (t, s), shifts in groups.items()]


def aggregate(
    volume: BandedVolume,
    penalties: Penalties = Penalties(),
    guide: np.ndarray | None = None,
    directions: tuple[tuple[int, int], ...] = DIRECTIONS_8,
    other: np.ndarray | None = None,
) -> np.ndarray:
    """Sum of the SGM path costs over ``directions``: float32 (H, W, K), same offsets.

    ``guide`` is the left grey image (H, W), float32 in 0..1, required when the
    penalties are adaptive or ``edges``; ``other`` is the right image in the same frame
    (pixel (y, x) at disparity d sees other[y, x - d]), required with ``edges``.
    """
    if (penalties.adaptive or penalties.edges) and guide is None:
        raise ValueError("adaptive or edge penalties need the guide image")
    if penalties.edges and (other is None or other.shape != guide.shape):  # type: ignore[union-attr]
        raise ValueError("edge penalties need the other image, shaped as the guide")
    cost, offset = volume.cost, volume.offset
    total = np.zeros_like(cost)
    dense = bool((offset == offset.flat[0]).all()) if offset.size else True
    for transposed, step, shifts in _scan_groups(directions):
        if transposed:
            c = cost.transpose(1, 0, 2)
            o = offset.T
            g = guide.T if guide is not None else None
            j = other.T if other is not None else None
            out = total.transpose(1, 0, 2)
        else:
            c, o, g, j, out = cost, offset, guide, other, total
        edges = (
            _OtherEdges(j, o, c.shape[2], step, transposed, penalties.tau)
            if j is not None and penalties.edges
            else None
        )
        _scan(c, o, g, out, step, shifts, penalties, dense, edges)
    return total


def _grey_steps(img: np.ndarray, i: int, ip: int, shift: int, tau: float, scratch: np.ndarray, out: np.ndarray) -> None:
    """``out`` (n1,) = |img[i, j] - img[ip, j - shift]| >= tau: a grey step along a path between
    a row's pixels and the previous ones; a previous pixel outside the image makes no step."""
    _shift_rows(img[ip], shift, np.nan, scratch)
    np.subtract(img[i], scratch, out=scratch)
    with np.errstate(invalid="ignore"):  # NaN (before the image) compares False
        np.greater_equal(np.abs(scratch, out=scratch), tau, out=out, casting="unsafe")


class _OtherEdges:
    """Where the other image has a grey step of at least ``tau`` along a scan, per cell of a row
    of the scan: D2(i, j, d) = |J(p - d) - J(p - r - d)| >= tau (uint8 0 or 1); cells whose
    right pixel (or the one before it) lies outside the image count as flat. The steps are kept
    in zero-padded arrays, so that each row's cells are one ``np.take``, with the cells' indices
    cached while a row's offsets repeat (dense volumes)."""

    def __init__(self, other: np.ndarray, offset: np.ndarray, k: int, step: int, transposed: bool, tau: float) -> None:
        self.other, self.offset, self.k, self.step, self.transposed, self.tau = other, offset, k, step, transposed, tau
        n0, n1 = other.shape
        # a cell's right pixel lies within reach + k of the image (|offset| <= reach)
        self.pad = (int(np.abs(offset).max()) if offset.size else 0) + k + 1
        self._key: np.ndarray | None = None
        self._index = np.empty((n1, k), np.intp)
        if transposed:
            # the scan runs along x (axis 0): the step of J between x - step and x, per position x
            edge = np.zeros((n0 + 2 * self.pad, n1), np.uint8)
            a = np.arange(n0)
            prev = a - step
            have = (prev >= 0) & (prev < n0)
            edge[a[have] + self.pad] = np.abs(other[a[have]] - other[prev[have]]) >= tau
            self._flat = edge.ravel()
            self._rows = np.empty((n1, k), np.intp)
        else:
            self._row = np.zeros(n1 + 2 * self.pad, np.uint8)
            self._scratch = np.empty(n1, np.float32)

    def _cell_index(self, i: int) -> np.ndarray:
        """Per cell (n1, k): the padded place of its right pixel, relative to the scan position
        (transposed) or absolute (rows); recomputed only when the row's offsets change."""
        off = self.offset[i]
        if self._key is None or not np.array_equal(off, self._key):
            n1 = off.shape[0]
            d = off[:, None].astype(np.intp) + np.arange(self.k, dtype=np.intp)[None, :]
            cols = np.arange(n1, dtype=np.intp)[:, None]
            self._index[...] = (self.pad - d) * n1 + cols if self.transposed else cols - d + self.pad
            self._key = off.copy()
        return self._index

    def at(self, i: int, shifts: list[int], out: np.ndarray) -> None:
        """``out`` (npath, n1, k) uint8 = D2 >= tau for row ``i`` of the scan, one path per shift."""
        index = self._cell_index(i)
        if self.transposed:
            np.add(index, i * self.other.shape[1], out=self._rows)
            np.take(self._flat, self._rows, out=out[0])
            return
        n1 = self.other.shape[1]
        core = self._row[self.pad : self.pad + n1]
        for q, t in enumerate(shifts):
            _grey_steps(self.other, i, i - self.step, t, self.tau, self._scratch, core)
            np.take(self._row, index, out=out[q])


def _shift_rows(src: np.ndarray, shift: int, fill, dst: np.ndarray) -> None:
    """dst[j] = src[j - shift] along axis 0, ``fill`` where j - shift is outside."""
    if shift == 0:
        dst[...] = src
    elif shift > 0:
        dst[shift:] = src[:-shift]
        dst[:shift] = fill
    else:
        dst[:shift] = src[-shift:]
        dst[shift:] = fill


def _scan(
    cost: np.ndarray,
    offset: np.ndarray,
    guide: np.ndarray | None,
    total: np.ndarray,
    step: int,
    shifts: list[int],
    pen: Penalties,
    dense: bool,
    edges: _OtherEdges | None = None,
) -> None:
    """Advance the paths of one scan order over axis 0, adding each L_r into ``total``."""
    n0, n1, k = cost.shape
    npath = len(shifts)
    f32 = np.float32
    p1 = f32(pen.p1)
    prev = np.full((npath, n1, k), INVALID, f32)
    cur = np.empty_like(prev)
    # ext[..., j] holds the previous pixel's L at disparity offset + j - 1 (j = 0 .. K + 1)
    ext = np.full((npath, n1, k + 2), INVALID, f32)
    mid = ext[:, :, 1 : k + 1]
    tmp = np.empty_like(prev)
    mprev = np.empty((npath, n1, 1), f32)
    malign = np.empty_like(mprev)
    p2 = np.empty((npath, n1, 1), f32)
    p2.fill(pen.p2)
    if edges is not None:
        # per-cell penalties from a table: index = left step + right step (0, 1, 2), plus 3 on
        # vertical paths (P1 further divided there)
        p1c = np.empty((npath, n1, k), f32)
        p2c = np.empty((npath, n1, k), f32)
        left_edge = np.empty((npath, n1, 1), bool)
        right_edge = np.empty((npath, n1, k), np.uint8)
        table = np.empty((npath, n1, k), np.uint8)
        div = np.array([1.0, pen.q1, pen.q1 * pen.q2], np.float64)
        lut1 = np.concatenate([pen.p1 / div, pen.p1 / div / pen.vertical]).astype(f32)
        lut2 = np.concatenate([pen.p2 / div, pen.p2 / div]).astype(f32)
        vertical = np.array([t == 0 and not edges.transposed for t in shifts])
    if not dense:
        # prev_pad[..., M + 1 + j] = shifted L at band index j; INVALID around it, so that
        # the K + 2 cells for an offset change delta start at M + delta (|delta| <= M).
        reach = k + 1
        prev_pad = np.full((npath, n1, k + 2 + 2 * reach), INVALID, f32)
        windows = np.lib.stride_tricks.sliding_window_view(prev_pad, k + 2, axis=2)
        qq = np.arange(npath)[:, None]
        jj = np.arange(n1)[None, :]
        dshift = np.empty((npath, n1), np.int32)
    order = range(n0) if step > 0 else range(n0 - 1, -1, -1)
    first = True
    for i in order:
        if first:
            # Paths start here: L = C, written as a step from an all-INVALID previous row.
            mprev.fill(INVALID)
        else:
            np.min(prev, axis=2, keepdims=True, out=mprev)
        for q, t in enumerate(shifts):
            _shift_rows(mprev[q], t, INVALID, malign[q])
        if first or dense:
            for q, t in enumerate(shifts):
                _shift_rows(prev[q], t, INVALID, mid[q])
        else:
            ip = i - step
            for q, t in enumerate(shifts):
                _shift_rows(offset[ip], t, 0, dshift[q])
                np.subtract(offset[i], dshift[q], out=dshift[q])
                if t > 0:
                    dshift[q, :t] = 0
                elif t < 0:
                    dshift[q, t:] = 0
            np.clip(dshift, -reach, reach, out=dshift)
            dshift += reach
            for q, t in enumerate(shifts):
                _shift_rows(prev[q], t, INVALID, prev_pad[q, :, reach + 1 : reach + 1 + k])
            ext[...] = windows[qq, jj, dshift]
        if pen.adaptive and not first:
            assert guide is not None  # checked by aggregate()
            ip = i - step
            for q, t in enumerate(shifts):
                gp = p2[q, :, 0]
                _shift_rows(guide[ip], t, 0, gp)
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
                _grey_steps(guide, i, ip, t, pen.tau, p2[q, :, 0], left_edge[q, :, 0])  # p2: scratch here
            edges.at(i, shifts, right_edge)
            np.add(right_edge, left_edge, out=table)
            if vertical.any():
                table[vertical] += 3
            np.take(lut1, table, out=p1c)
            np.take(lut2, table, out=p2c)
        pen1 = p1c if edges is not None and not first else p1
        pen2 = p2c if edges is not None and not first else p2
        # cur = min(L[d], L[d - 1] + P1, L[d + 1] + P1, m + P2) - m + C
        np.add(ext[:, :, :k], pen1, out=cur)
        np.add(ext[:, :, 2:], pen1, out=tmp)
        np.minimum(cur, tmp, out=cur)
        np.minimum(cur, mid, out=cur)
        # m + P2: per pixel (npath, n1, 1), or per cell with edge penalties
        jump = mprev if pen2 is p2 else tmp
        np.add(malign, pen2, out=jump)
        np.minimum(cur, jump, out=cur)
        cur -= malign
        cur += cost[i]
        total[i] += cur.sum(axis=0) if npath > 1 else cur[0]
        prev, cur = cur, prev
        first = False
