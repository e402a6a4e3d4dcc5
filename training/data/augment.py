"""Augmentations that keep the disparity exact: vertical flip, horizontal shear (integer row
shifts of both views), blur, per-view gain, gamma and noise, and saturation (``saturate``)."""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter

from training.data.sample import StereoSample


def _shift_rows(a: np.ndarray, shifts: np.ndarray, fill) -> np.ndarray:
    h, w = a.shape
    cols = np.arange(w)[None, :] - shifts[:, None]
    ok = (cols >= 0) & (cols < w)
    out = np.take_along_axis(a, np.clip(cols, 0, w - 1), axis=1)
    return np.where(ok, out, fill)


def augment(s: StereoSample, rng: np.random.Generator, strength: float = 1.0) -> StereoSample:
    left, right, disp, occ = s.left, s.right, s.disparity, s.occluded
    if rng.random() < 0.5:
        left, right, disp, occ = left[::-1], right[::-1], disp[::-1], occ[::-1]
    if rng.random() < 0.3 * strength:
        # the same shift for a row in both views keeps x_l - x_r, so the disparity is unchanged
        slope = rng.uniform(-0.15, 0.15)
        shifts = np.rint(slope * (np.arange(left.shape[0]) - left.shape[0] / 2)).astype(np.int64)
        left, right = _shift_rows(left, shifts, 0.5), _shift_rows(right, shifts, 0.5)
        disp = _shift_rows(disp, shifts, np.nan)
        occ = _shift_rows(occ, shifts, False)
    if rng.random() < 0.3 * strength:
        sig = rng.uniform(0.3, 1.2)
        left, right = gaussian_filter(left, sig), gaussian_filter(right, rng.choice([sig, sig * rng.uniform(0.7, 1.3)]))
    views = []
    for img in (left, right):
        img = np.clip(img, 0, None) * rng.uniform(1 - 0.2 * strength, 1 + 0.2 * strength)
        img = np.power(np.clip(img, 1e-4, None), rng.uniform(1 - 0.2 * strength, 1 + 0.2 * strength))
        img = img + rng.normal(0, rng.uniform(0, 0.02 * strength), img.shape)
        views.append(np.ascontiguousarray(img, dtype=np.float32))
    return StereoSample(views[0], views[1], np.ascontiguousarray(disp), np.ascontiguousarray(occ), s.source)


def saturate(s: StereoSample, rng: np.random.Generator, shadows: tuple[float, float] = (0.15, 0.5)) -> StereoSample:
    """The pair through one tone curve that clips its shadows (and half the time its highlights)
    to a constant, as an under- or over-exposed sensor does: a share of the left view drawn from
    ``shadows`` (and up to 15% more at the top) becomes exactly flat, 0 or 1. Both views share
    the curve, so the pair stays photometrically consistent; disparity and occlusion are kept."""
    lo = float(np.quantile(s.left, rng.uniform(*shadows)))
    hi = float(np.quantile(s.left, 1.0 - rng.uniform(0.0, 0.15))) if rng.random() < 0.5 else float(s.left.max())
    scale = np.float32(1.0 / max(hi - lo, 1e-3))
    views = [np.clip((img - np.float32(lo)) * scale, 0.0, 1.0).astype(np.float32) for img in (s.left, s.right)]
    return StereoSample(views[0], views[1], s.disparity, s.occluded, s.source)
