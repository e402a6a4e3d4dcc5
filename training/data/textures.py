"""Procedural grey textures (float arrays about 0..1) on a world grid."""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter, zoom


def fractal_noise(
    rng: np.random.Generator,
    shape: tuple[int, int],
    octaves: int = 5,
    persistence: float = 0.55,
    base: float = 32.0,
    anisotropy: float = 1.0,
) -> np.ndarray:
    """Sum of smoothed white noise at halving scales, normalised to zero mean, unit std."""
    out = np.zeros(shape)
    amp, scale = 1.0, base
    for _ in range(octaves):
        sy, sx = max(scale, 0.5), max(scale * anisotropy, 0.5)
        gh, gw = max(2, int(shape[0] / sy) + 2), max(2, int(shape[1] / sx) + 2)
        g = rng.standard_normal((gh, gw))
        up = zoom(g, (shape[0] / gh * 1.0001, shape[1] / gw * 1.0001), order=3)[: shape[0], : shape[1]]
        if up.shape != shape:
            up = np.pad(up, ((0, shape[0] - up.shape[0]), (0, shape[1] - up.shape[1])), mode="edge")
        out += amp * up
        amp *= persistence
        scale /= 2
    return (out - out.mean()) / (out.std() + 1e-9)


def speckle(rng: np.random.Generator, shape: tuple[int, int], sigma: float = 0.7) -> np.ndarray:
    """Fine-grained noise (grain of gravel, foliage), zero mean, unit std."""
    g = gaussian_filter(rng.standard_normal(shape), sigma)
    return g / (g.std() + 1e-9)


def tiles(u: np.ndarray, v: np.ndarray, period: float, rng: np.random.Generator) -> np.ndarray:
    """Roof tiles: rows across ``u`` with a saw-tooth profile and staggered joints along ``v``."""
    row = np.floor(u / period)
    frac = u / period - row
    profile = 0.6 + 0.4 * frac  # each row brightens towards its lower edge
    joint = ((v / (period * 1.3) + 0.5 * (row % 2)) % 1.0) < 0.12
    return np.where(joint, 0.35, profile) + 0.05 * rng.standard_normal(u.shape)


def windows(z: np.ndarray, along: np.ndarray, floor_h: float, spacing: float, base: float, glass: float) -> np.ndarray:
    """Facade: floors every ``floor_h`` of height with windows every ``spacing`` along the wall."""
    in_floor = (z / floor_h) % 1.0
    in_bay = (along / spacing) % 1.0
    win = (in_floor > 0.35) & (in_floor < 0.8) & (in_bay > 0.25) & (in_bay < 0.75)
    return np.where(win, glass, base)
