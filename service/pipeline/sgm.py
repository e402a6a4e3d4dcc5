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
    """

    p1: float = 0.1
    p2: float = 0.5
    adaptive: bool = False
    alpha: float = 0.05
    beta: float = 0.1
    gamma: float = 0.2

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
) -> np.ndarray:
    """Sum of the SGM path costs over ``directions``: float32 (H, W, K), same offsets.

    ``guide`` is the left grey image (H, W), float32 in 0..1, required when the
    penalties are adaptive.
    """
    if penalties.adaptive and guide is None:
        raise ValueError("adaptive P2 needs the guide image")
    cost, offset = volume.cost, volume.offset
    total = np.zeros_like(cost)
    dense = bool((offset == offset.flat[0]).all()) if offset.size else True
    for transposed, step, shifts in _scan_groups(directions):
        if transposed:
            c = cost.transpose(1, 0, 2)
            o = offset.T
            g = guide.T if guide is not None else None
            out = total.transpose(1, 0, 2)
        else:
            c, o, g, out = cost, offset, guide, total
        _scan(c, o, g, out, step, shifts, penalties, dense)
    return total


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
        # cur = min(L[d], L[d - 1] + P1, L[d + 1] + P1, m + P2) - m + C
        np.add(ext[:, :, :k], p1, out=cur)
        np.add(ext[:, :, 2:], p1, out=tmp)
        np.minimum(cur, tmp, out=cur)
        np.minimum(cur, mid, out=cur)
        np.add(malign, p2, out=mprev)
        np.minimum(cur, mprev, out=cur)
        cur -= malign
        cur += cost[i]
        total[i] += cur.sum(axis=0) if npath > 1 else cur[0]
        prev, cur = cur, prev
        first = False
