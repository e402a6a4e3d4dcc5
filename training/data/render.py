"""Epipolar stereo rendering of a height field with a z-buffer: exact disparity and occlusion.

A world point (X, y) with height Z has disparity d = d0 + k * Z (k: pixels per unit of height,
the base-to-height ratio); it appears at x_l = X + d / 2 in the left view and x_r = X - d / 2 in
the right view, so x_l - x_r = d. Each row is rendered by inverting x_v(X) segment by segment on
a fine grid of X: steep segments (building edges) become facades, seen by one view only, and
where several world points land on the same view position the highest (nearest) wins.
Views are supersampled 3x along x and averaged; the left disparity is that of the point seen at
each pixel centre, and a left pixel is occluded when the right view sees a nearer point at
x - d (or x - d leaves the image).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

SUB = 3  # sub-samples per pixel along x (odd: the middle one is the pixel centre)

Facade = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


def _render_view(
    height: np.ndarray,
    albedo: np.ndarray,
    k: float,
    d0: float,
    side: float,
    width: int,
    margin: int,
    facade: Facade,
    wall_slope: float,
):
    """(values (H, width*SUB), height seen (H, width*SUB)) of one view.

    ``height`` and ``albedo`` are sampled on world columns X = j / SUB - margin.
    """
    h, n = height.shape
    xw = np.arange(n, dtype=np.float64) / SUB - margin
    d = d0 + k * height
    xv = xw[None, :] + side * d  # view position of each world sample
    a, b = xv[:, :-1], xv[:, 1:]
    # output sub-sample p stands for view position (p - SUB // 2) / SUB: pixel i's middle one is i
    c = SUB // 2
    lo = np.ceil(np.minimum(a, b) * SUB + c)
    hi = np.floor(np.maximum(a, b) * SUB + c)
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, width * SUB - 1)
    count = np.maximum(hi - lo + 1, 0).astype(np.int64)
    seg = np.repeat(np.arange(count.size), count.ravel())
    first = np.repeat(lo.ravel(), count.ravel())
    start = np.repeat(np.cumsum(count.ravel()) - count.ravel(), count.ravel())
    pos = first + (np.arange(seg.size) - start)  # output sub-sample index
    row, col = np.divmod(seg, n - 1)
    xa, xb = a.ravel()[seg], b.ravel()[seg]
    t = np.where(np.abs(xb - xa) > 1e-9, ((pos - c) / SUB - xa) / np.where(np.abs(xb - xa) > 1e-9, xb - xa, 1), 0.5)
    t = np.clip(t, 0, 1)
    za, zb = height[row, col], height[row, col + 1]
    z = za + t * (zb - za)
    va, vb = albedo[row, col], albedo[row, col + 1]
    val = va + t * (vb - va)
    # facades: segments much steeper in the view than on the ground
    wall = np.abs(zb - za) * k > wall_slope / SUB
    if wall.any():
        xwall = xw[col[wall]] + 0.5 / SUB
        val[wall] = facade(row[wall], xwall, z[wall])
    # z-buffer: per (row, pos) keep the highest point
    key = row * (width * SUB) + pos.astype(np.int64)
    order = np.lexsort((-z, key))
    key_sorted = key[order]
    keep = np.ones(order.size, bool)
    keep[1:] = key_sorted[1:] != key_sorted[:-1]
    win = order[keep]
    img = np.zeros(h * width * SUB, np.float64)
    zbuf = np.full(h * width * SUB, -np.inf)
    img[key[win]] = val[win]
    zbuf[key[win]] = z[win]
    return img.reshape(h, width * SUB), zbuf.reshape(h, width * SUB)


def render_pair(
    height: np.ndarray,
    albedo: np.ndarray,
    k: float,
    d0: float,
    width: int,
    margin: int,
    facade: Facade,
    wall_slope: float = 1.5,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(left, right, left disparity, left occlusion) of a height field sampled SUB x per pixel.

    ``height``/``albedo`` are (H, (width + 2 * margin) * SUB) on world columns
    X = j / SUB - margin; ``margin`` must exceed half the largest |disparity|.
    """
    left_s, zl = _render_view(height, albedo, k, d0, +0.5, width, margin, facade, wall_slope)
    right_s, zr = _render_view(height, albedo, k, d0, -0.5, width, margin, facade, wall_slope)
    h = height.shape[0]
    left = left_s.reshape(h, width, SUB).mean(axis=2)
    right = right_s.reshape(h, width, SUB).mean(axis=2)
    zc = zl[:, SUB // 2 :: SUB]  # the point seen at each left pixel centre
    disp = d0 + k * zc
    x = np.arange(width)[None, :]
    xr = x - disp
    xi = np.clip(np.rint(xr * SUB).astype(np.int64) + SUB // 2, 0, width * SUB - 1)
    z_seen = np.take_along_axis(zr, xi, axis=1)
    occluded = (xr < -0.5) | (xr > width - 0.5) | ((z_seen - zc) * k > 0.5) | ~np.isfinite(zc)
    disp = np.where(np.isfinite(zc), disp, np.nan)
    return left.astype(np.float32), right.astype(np.float32), disp.astype(np.float32), occluded
