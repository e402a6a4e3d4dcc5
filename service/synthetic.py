"""Synthetic stereo pairs with exact ground truth, for tests, demos and benchmarks.

A scene is a set of planar surfaces: a slanted background plane and fronto-parallel or
slanted rectangles in front of it. Each surface carries its own random-dot texture, attached
to the left view's coordinates. Both views are rendered with a z-buffer (larger disparity =
nearer), so the left disparity and the occlusion mask (left pixels hidden in the right view)
are exact. Disparity sign: left (x, y) matches right (x - d, y).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Plane:
    """d(x, y) = a + b * x + c * y over the left-view rectangle [x0, x1) x [y0, y1) (None = all)."""

    a: float
    b: float = 0.0
    c: float = 0.0
    rect: tuple[int, int, int, int] | None = None


@dataclass
class SyntheticPair:
    left: np.ndarray  # float32 0..1
    right: np.ndarray
    disparity: np.ndarray  # float32, left view
    occluded: np.ndarray  # bool, left pixels not visible in the right view

    def as_uint(self, bits: int = 8) -> tuple[np.ndarray, np.ndarray]:
        """The two views quantised to ``bits`` (8 -> uint8, up to 16 -> uint16)."""
        top = 2**bits - 1
        dtype = np.uint8 if bits <= 8 else np.uint16
        q = lambda im: np.clip(np.rint(im * top), 0, top).astype(dtype)  # noqa: E731
        return q(self.left), q(self.right)


def _texture(rng: np.random.Generator, shape: tuple[int, int], grain: float) -> tuple[np.ndarray, float]:
    """Random dots on a grid ``grain`` pixels apart (sampled bilinearly), float32 0..1."""
    h, w = shape
    gh, gw = int(np.ceil(h / grain)) + 2, int(np.ceil(w / grain)) + 2
    return rng.random((gh, gw)).astype(np.float32), grain


def _sample(tex: tuple[np.ndarray, float], xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    grid, grain = tex
    gx = np.clip(xs / grain + 1, 0, grid.shape[1] - 1.001)
    gy = np.clip(ys / grain + 1, 0, grid.shape[0] - 1.001)
    x0, y0 = np.floor(gx).astype(int), np.floor(gy).astype(int)
    fx, fy = gx - x0, gy - y0
    top = grid[y0, x0] * (1 - fx) + grid[y0, x0 + 1] * fx
    bot = grid[y0 + 1, x0] * (1 - fx) + grid[y0 + 1, x0 + 1] * fx
    return (top * (1 - fy) + bot * fy).astype(np.float32)


def render(
    shape: tuple[int, int], planes: list[Plane], seed: int = 0, grain: float = 1.0, noise: float = 0.0
) -> SyntheticPair:
    """Render a left/right pair of ``planes`` (the first one should cover the whole image)."""
    rng = np.random.default_rng(seed)
    h, w = shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    textures = [_texture(rng, (h, w + 512), grain) for _ in planes]

    def covers(p: Plane, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        if p.rect is None:
            return np.ones(x.shape, bool)
        x0, y0, x1, y1 = p.rect
        return (x >= x0) & (x < x1) & (y >= y0) & (y < y1)

    # Left view: the nearest surface at each left pixel.
    disp_l = np.full((h, w), -np.inf)
    left = np.zeros((h, w), np.float32)
    for p, tex in zip(planes, textures):
        d = p.a + p.b * xs + p.c * ys
        on = covers(p, xs, ys) & (d > disp_l)
        disp_l[on] = d[on]
        left[on] = _sample(tex, xs[on] + 256, ys[on])
    # Right view: at right pixel xr, a surface's left coordinate solves x - d(x, y) = xr.
    disp_r = np.full((h, w), -np.inf)
    right = np.zeros((h, w), np.float32)
    for p, tex in zip(planes, textures):
        x = (xs + p.a + p.c * ys) / (1.0 - p.b)
        d = p.a + p.b * x + p.c * ys
        on = covers(p, x, ys) & (d > disp_r)
        disp_r[on] = d[on]
        right[on] = _sample(tex, x[on] + 256, ys[on])
    # Occluded: the right view at x - d shows a nearer surface, or x - d leaves the image.
    xr = xs - disp_l
    xi = np.clip(np.rint(xr).astype(int), 0, w - 1)
    seen = disp_r[ys.astype(int), xi]
    occluded = (xr < -0.5) | (xr > w - 0.5) | (seen > disp_l + 0.5)
    if noise:
        left = left + rng.normal(0, noise, left.shape).astype(np.float32)
        right = right + rng.normal(0, noise, right.shape).astype(np.float32)
    return SyntheticPair(left.astype(np.float32), right.astype(np.float32), disp_l.astype(np.float32), occluded)


def random_dot_scene(size: int = 256, seed: int = 0, noise: float = 0.01, depth: float = 1.0) -> SyntheticPair:
    """The standard test scene: slanted background with negative and positive disparities,
    a fronto-parallel box, a slanted box and a box at negative disparity.

    Disparities span about -9 .. 14 px, times ``depth``.
    """
    s, k = size, depth
    planes = [
        Plane(-6.0 * k, 10.0 * k / s, 2.0 * k / s),  # background from -6 to about +6
        Plane(14.0 * k, rect=(s // 5, s // 5, s // 2, s // 2)),
        Plane(6.0 * k, 4.0 * k / s, 0.0, rect=(int(0.55 * s), int(0.3 * s), int(0.85 * s), int(0.7 * s))),
        Plane(-9.0 * k, rect=(int(0.25 * s), int(0.7 * s), int(0.6 * s), int(0.9 * s))),
    ]
    return render((s, s), planes, seed=seed, noise=noise)
