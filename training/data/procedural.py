"""Procedural aerial-like scenes: terrain, buildings (flat and gabled roofs, facades), trees,
roads and cast shadows, rendered as an epipolar pair with exact disparity and occlusion.

Heights are in metres; the disparity is d = d0 + k * Z with k (pixels per metre) drawn per scene,
which plays the base-to-height ratio. Output in 8-bit or simulated 16-bit (11-12 bits
effective, with sensor noise); see ``AerialSceneConfig``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter, map_coordinates

from training.data import textures
from training.data.render import SUB, render_pair
from training.data.sample import StereoSample


@dataclass
class AerialSceneConfig:
    size: tuple[int, int] = (192, 256)  # H, W pixels
    k_range: tuple[float, float] = (0.3, 1.6)  # px of disparity per metre (B/H at GSD)
    d0_range: tuple[float, float] = (-12.0, 12.0)
    buildings: tuple[int, int] = (2, 9)
    trees: tuple[int, int] = (0, 25)
    roads: tuple[int, int] = (0, 3)
    noise: tuple[float, float] = (0.003, 0.02)
    sixteen_bit: float = 0.3  # probability of a 12-bit-in-16 simulation
    radiometry: bool = True  # per-view gain, gamma, noise and quantisation (off: exact renders)
    sun_elevation_deg: tuple[float, float] = (25.0, 65.0)
    shadow_strength: tuple[float, float] = (0.35, 0.65)  # light left in cast shadows
    gamma: tuple[float, float] = (0.85, 1.15)  # per view
    blur_px: float = 0.0  # Gaussian sensor blur (sigma, px) before the noise


def _rotated_box(xs, ys, cx, cy, hw, hh, ang):
    c, s = np.cos(ang), np.sin(ang)
    u = (xs - cx) * c + (ys - cy) * s
    v = -(xs - cx) * s + (ys - cy) * c
    return (np.abs(u) <= hw) & (np.abs(v) <= hh), u, v


def aerial_scene(rng: np.random.Generator, cfg: AerialSceneConfig = AerialSceneConfig()) -> StereoSample:
    h, w = cfg.size
    k = rng.uniform(*cfg.k_range)
    d0 = rng.uniform(*cfg.d0_range)
    max_z = 32.0
    margin = int(np.ceil(abs(d0) / 2 + k * max_z / 2)) + 4
    n = (w + 2 * margin) * SUB
    # world grid: rows y, columns X = j / SUB - margin (pixels)
    ys, xs = np.mgrid[0:h, 0:n].astype(np.float64)
    xs = xs / SUB - margin
    shape = (h, n)

    # terrain and ground cover
    terrain = (
        rng.uniform(0, 4) * textures.fractal_noise(rng, shape, 3, 0.5, base=96.0 * SUB) + rng.uniform(-3, 3) * ys / h
    )
    ground = 0.45 + 0.12 * textures.fractal_noise(rng, shape, 6, 0.6, base=48.0 * SUB, anisotropy=SUB)
    ground += 0.05 * textures.speckle(rng, shape, 0.8)
    if rng.random() < 0.4:  # fields: homogeneous parcels
        parcels = np.floor(xs / rng.uniform(30, 90)) + 7 * np.floor(ys / rng.uniform(30, 90))
        ground = 0.7 * ground + 0.3 * (0.3 + 0.4 * ((parcels * 0.618) % 1.0))
    height = terrain.copy()
    albedo = ground
    kind = np.zeros(shape, np.int8)  # 0 ground, 1 road, 2 roof, 3 tree

    for _ in range(rng.integers(*cfg.roads, endpoint=True)):
        ang = rng.uniform(0, np.pi)
        off = rng.uniform(-0.5, 0.5) * w
        dist = (xs - w / 2) * np.sin(ang) - (ys - h / 2) * np.cos(ang) - off
        along = (xs - w / 2) * np.cos(ang) + (ys - h / 2) * np.sin(ang)
        half = rng.uniform(3, 8)
        road = np.abs(dist) < half
        tone = rng.uniform(0.2, 0.4) + 0.03 * textures.speckle(rng, shape, 0.6)
        marks = (np.abs(dist) < 0.4) & ((along / 6.0) % 1.0 < 0.5)
        albedo = np.where(road, np.where(marks, 0.85, tone), albedo)
        kind[road] = 1

    for _ in range(rng.integers(*cfg.buildings, endpoint=True)):
        cx, cy = rng.uniform(-margin, w + margin), rng.uniform(0, h)
        hw, hh = rng.uniform(6, 40), rng.uniform(6, 30)
        ang = rng.choice([0.0, np.pi / 2, rng.uniform(0, np.pi)])
        inside, u, v = _rotated_box(xs, ys, cx, cy, hw, hh, ang)
        if not inside.any():
            continue
        base = np.median(terrain[inside])
        bh = rng.uniform(3, 24)
        gabled = rng.random() < 0.5
        if gabled:
            ridge = rng.uniform(0.3, 0.8) * hh
            roof = base + bh + ridge * (1 - np.abs(v) / hh)
            period = rng.uniform(2.0, 5.0)
            roof_tone = rng.uniform(0.3, 0.7)
            tex = roof_tone * textures.tiles(np.abs(v), u, period, rng)
            shade = np.where(v > 0, rng.uniform(0.75, 1.0), rng.uniform(1.0, 1.2))
            tex = tex * shade
        else:
            roof = base + bh + np.zeros_like(u)
            roof_tone = rng.uniform(0.35, 0.85)
            grain = rng.uniform(0.0, 0.05)  # some flat roofs are almost textureless
            tex = roof_tone + grain * textures.speckle(rng, shape, 1.0)
            if rng.random() < 0.4:  # roof equipment blocks
                for _ in range(rng.integers(1, 4)):
                    bx, by = rng.uniform(-hw, hw) * 0.7, rng.uniform(-hh, hh) * 0.7
                    box = (np.abs(u - bx) < rng.uniform(1.5, 4)) & (np.abs(v - by) < rng.uniform(1.5, 4))
                    roof = np.where(box, roof + rng.uniform(1, 3), roof)
                    tex = np.where(box, roof_tone * rng.uniform(0.6, 1.3), tex)
        higher = inside & (roof > height)
        height = np.where(higher, roof, height)
        albedo = np.where(higher, tex, albedo)
        kind[higher] = 2

    for _ in range(rng.integers(*cfg.trees, endpoint=True)):
        cx, cy = rng.uniform(-margin, w + margin), rng.uniform(0, h)
        r = rng.uniform(2.5, 9)
        rr = np.hypot(xs - cx, ys - cy) / r
        crown = rr < 1 + 0.25 * textures.speckle(rng, shape, 2.0) * (rr < 1.6)
        if not crown.any():
            continue
        th = np.median(terrain[crown]) + rng.uniform(4, 14) * np.sqrt(np.clip(1 - rr**2, 0, 1)) + rng.uniform(2, 5)
        higher = crown & (th > height)
        foliage = rng.uniform(0.15, 0.35) + 0.1 * textures.speckle(rng, shape, 0.7)
        height = np.where(higher, th, height)
        albedo = np.where(higher, foliage, albedo)
        kind[higher] = 3

    albedo = albedo * _shadows(rng, height, k, cfg)
    height = height - height.min()
    height = np.minimum(height, max_z)

    floor_h = rng.uniform(2.8, 3.6)
    spacing = rng.uniform(2.0, 4.0)
    wall_tone, glass = rng.uniform(0.4, 0.8), rng.uniform(0.1, 0.3)

    def facade(rows, xw, z):
        return textures.windows(z, rows + xw, floor_h, spacing, wall_tone, glass) + 0.03 * rng.standard_normal(z.shape)

    left, right, disp, occ = render_pair(height, albedo, k, d0, w, margin, facade)
    if cfg.radiometry:
        left, right = _radiometry(rng, left, right, cfg)
    return StereoSample(left, right, disp, occ, source="aerial")


def _shadows(rng: np.random.Generator, height: np.ndarray, k: float, cfg: AerialSceneConfig) -> np.ndarray:
    """Multiplicative shading: cast shadows by ray marching towards the sun, plus sky light."""
    h, n = height.shape
    az = rng.uniform(0, 2 * np.pi)
    elev = np.deg2rad(rng.uniform(*cfg.sun_elevation_deg))
    dy, dx = np.sin(az), np.cos(az) * SUB  # world columns are SUB per pixel
    ys, xs = np.mgrid[0:h, 0:n].astype(np.float64)
    lit = np.ones((h, n), bool)
    for t in np.arange(1.0, 40.0, 1.0):
        zt = map_coordinates(height, [ys + t * dy, xs + t * dx], order=1, mode="nearest")
        lit &= zt <= height + t * np.tan(elev)
    strength = rng.uniform(*cfg.shadow_strength)
    shade = np.where(lit, 1.0, strength)
    return gaussian_filter(shade, (0.6, 0.6 * SUB))


def _radiometry(rng: np.random.Generator, left: np.ndarray, right: np.ndarray, cfg: AerialSceneConfig):
    """Per-view gain, gamma and noise; optionally a 12-bit sensor stored in 16 bits."""
    out = []
    sixteen = rng.random() < cfg.sixteen_bit
    for img in (left, right):
        img = np.clip(img, 0, None) * rng.uniform(0.85, 1.15)
        img = np.power(np.clip(img, 1e-4, None), rng.uniform(*cfg.gamma))
        if cfg.blur_px > 0:
            img = gaussian_filter(img, cfg.blur_px)
        img = img + rng.normal(0, rng.uniform(*cfg.noise), img.shape)
        if sixteen:
            dn = np.clip(np.rint(img * rng.uniform(1200, 3800) + rng.uniform(50, 300)), 0, 4095)
            lo, hi = np.percentile(dn, [0.1, 99.9])
            img = (dn - lo) / max(hi - lo, 1.0)
        else:
            img = np.clip(np.rint(np.clip(img, 0, 1) * 255), 0, 255) / 255.0
        out.append(img.astype(np.float32))
    return out[0], out[1]
