"""Real photographs warped by random layered disparity fields with occlusions.

Photographs come from scikit-image's bundled samples (a fixed list of ordinary photos and
textures; its stereo pair with ground truth is deliberately excluded) or from any folder of
images the user points to. Layers (ellipses, boxes, polygons) at random slanted disparities
sit in front of a slanted background; each carries its own photo crop, and the pair is
rendered with the same z-buffer as the aerial scenes.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy.ndimage import map_coordinates

from service.io.images import to_grey
from training.data.render import SUB, render_pair
from training.data.sample import StereoSample

#: scikit-image samples used as textures. Never add ``stereo_motorcycle`` (it has ground truth).
SKIMAGE_PHOTOS = (
    "astronaut",
    "brick",
    "camera",
    "cat",
    "coffee",
    "coins",
    "grass",
    "gravel",
    "moon",
    "rocket",
    "page",
    "retina",
    "cell",
    "immunohistochemistry",
    "hubble_deep_field",
    "text",
)


@lru_cache(maxsize=1)
def photo_bank(folder: str | None = None) -> tuple[np.ndarray, ...]:
    """Grey photographs as float32 0..1: a user folder's images, else scikit-image's samples."""
    out = []
    if folder:
        import imagecodecs

        for p in sorted(Path(folder).iterdir()):
            if p.suffix.lower() in {".png", ".jpg", ".jpeg", ".tif", ".tiff"}:
                out.append(_grey(imagecodecs.imread(str(p))))
    else:
        from skimage import data

        for name in SKIMAGE_PHOTOS:
            try:
                out.append(_grey(getattr(data, name)()))
            except Exception:  # a sample that needs a download is skipped
                continue
    if not out:
        raise RuntimeError("no photographs available for the warping generator")
    return tuple(out)


def _grey(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim == 3:
        a = to_grey(a) if np.issubdtype(a.dtype, np.integer) else a[..., :3].mean(axis=2)
    a = a.astype(np.float32)
    lo, hi = np.percentile(a, [0.5, 99.5])
    return np.clip((a - lo) / max(hi - lo, 1e-6), 0, 1).astype(np.float32)


def _crop_sampler(rng: np.random.Generator, photo: np.ndarray, ys: np.ndarray, xs: np.ndarray) -> np.ndarray:
    """The photo mapped onto world coordinates by a random scale, rotation and offset."""
    scale = rng.uniform(0.5, 2.0)
    ang = rng.uniform(-0.4, 0.4)
    c, s = np.cos(ang), np.sin(ang)
    u = (xs * c - ys * s) / scale + rng.uniform(0, photo.shape[1])
    v = (xs * s + ys * c) / scale + rng.uniform(0, photo.shape[0])
    return map_coordinates(photo, [v, u], order=1, mode="mirror")


def warped_scene(
    rng: np.random.Generator,
    size: tuple[int, int] = (192, 256),
    layers: tuple[int, int] = (2, 8),
    disp_range: tuple[float, float] = (-30.0, 40.0),
    photos: tuple[np.ndarray, ...] | None = None,
    slant: float = 0.1,
    floor: tuple[float, float] | None = None,
) -> StereoSample:
    """A pair of photo-textured layers. ``slant``: the largest |slope| of a layer's disparity
    (px per px, both axes; the background's is half of it, at most 0.05 px). ``floor``: a
    ground plane below a random horizon whose disparity grows towards the image bottom at a
    slope drawn in that range (px per row), as a floor or a road seen from eye height."""
    photos = photos or photo_bank()
    h, w = size
    lo_d, hi_d = disp_range
    margin = int(max(abs(lo_d), abs(hi_d)) / 2) + 6
    n = (w + 2 * margin) * SUB
    ys, xs = np.mgrid[0:h, 0:n].astype(np.float64)
    xs = xs / SUB - margin
    base = rng.uniform(lo_d, lo_d + 0.5 * (hi_d - lo_d))
    tilt = min(0.05, slant / 2)
    height = base + rng.uniform(-tilt, tilt) * xs + rng.uniform(-tilt, tilt) * ys
    albedo = _crop_sampler(rng, photos[rng.integers(len(photos))], ys, xs)
    if floor is not None:
        horizon = rng.uniform(0.5, 0.8) * h
        # steep enough to be a floor, not so steep that it leaves the range before the bottom row
        rise = min(rng.uniform(*floor), (hi_d - 2 - base) / (h - horizon))
        ground = base + rise * (ys - horizon) + rng.uniform(-tilt, tilt) * xs
        below = (ys > horizon) & (ground > height)
        height = np.where(below, ground, height)
        albedo = np.where(below, _crop_sampler(rng, photos[rng.integers(len(photos))], ys, xs), albedo)
    for _ in range(rng.integers(*layers, endpoint=True)):
        cx, cy = rng.uniform(-margin, w + margin), rng.uniform(0, h)
        rx, ry = rng.uniform(5, 0.4 * w), rng.uniform(5, 0.4 * h)
        shape = rng.integers(3)
        if shape == 0:
            inside = ((xs - cx) / rx) ** 2 + ((ys - cy) / ry) ** 2 <= 1
        elif shape == 1:
            inside = (np.abs(xs - cx) <= rx) & (np.abs(ys - cy) <= ry)
        else:  # thin structure: a bar at a random angle
            ang = rng.uniform(0, np.pi)
            dist = np.abs((xs - cx) * np.sin(ang) - (ys - cy) * np.cos(ang))
            along = np.abs((xs - cx) * np.cos(ang) + (ys - cy) * np.sin(ang))
            inside = (dist <= rng.uniform(1.0, 4.0)) & (along <= rx)
        z = rng.uniform(lo_d, hi_d) + rng.uniform(-slant, slant) * (xs - cx) + rng.uniform(-slant, slant) * (ys - cy)
        front = inside & (z > height)
        if not front.any():
            continue
        tex = _crop_sampler(rng, photos[rng.integers(len(photos))], ys, xs)
        height = np.where(front, z, height)
        albedo = np.where(front, tex, albedo)
    height = np.clip(height, lo_d, hi_d)

    def facade(rows, xw, z):  # layer edges: the texture of the nearer layer at the edge
        cols = np.clip(np.rint((xw + margin) * SUB).astype(np.int64), 0, n - 1)
        return albedo[rows, cols]

    left, right, disp, occ = render_pair(height, albedo, 1.0, 0.0, w, margin, facade, wall_slope=1.5)
    return StereoSample(left, right, disp, occ, source="warped")
