"""Disparity intervals from one pyramid level to the next (MicMac's DilatAlti / DilatPlani)."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from scipy.ndimage import distance_transform_edt, maximum_filter, minimum_filter

#: the largest |disparity| (level pixels) whose intervals are held as int16: sums and widths of
#: two bounds stay inside int16
INT16_REACH = 2**14 - 1


def interval_dtype(disp_min: int, disp_max: int) -> type[np.signedinteger]:
    """int16 for a level whose range fits ``INT16_REACH`` (half the bytes of the level's two
    interval arrays, the largest it holds after its images), else int32."""
    return np.int16 if max(abs(disp_min), abs(disp_max)) <= INT16_REACH else np.int32


def upsample_disparity(disp: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Disparity of a level 1/2^(k+1) brought to level 1/2^k: nearest x2 in the plane, values x2
    (float32; rows and columns beyond twice the coarse size repeat the last ones)."""
    need = (math.ceil(shape[0] / 2), math.ceil(shape[1] / 2))
    src = 2.0 * disp[: need[0], : need[1]].astype(np.float32)
    if src.shape != need:
        src = np.pad(src, ((0, need[0] - src.shape[0]), (0, need[1] - src.shape[1])), mode="edge")
    up = np.empty(shape, np.float32)
    for dy in (0, 1):
        for dx in (0, 1):
            part = up[dy::2, dx::2]
            part[...] = src[: part.shape[0], : part.shape[1]]
    return up


def propagate(
    coarse_disp: np.ndarray,
    shape: tuple[int, int],
    disp_min: int,
    disp_max: int,
    dilate_disp: int = 7,
    dilate_plane: int = 3,
    dilate_plane_up: int | None = None,
    flagged_raw: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel search interval [lo, hi] (inclusive, ``interval_dtype``) at the finer level:
    the coarse disparity (NaN where it has none) upsampled x2, then ``dilate``d.
    ``flagged_raw`` (coarse shape, NaN elsewhere): the coarse winner-take-all disparities, before
    the left-right fill, at the pixels whose check failed; the maximum takes them too, so that a
    foreground edge the fill gave the background (occluded) or a median (mismatched) stays under
    the upper bound."""
    raw = None if flagged_raw is None else (lambda: upsample_disparity(flagged_raw, shape))
    # no name here holds the upsampled map: ``dilate`` frees it once its bounds are taken
    return dilate(
        upsample_disparity(coarse_disp, shape), disp_min, disp_max, dilate_disp, dilate_plane, dilate_plane_up, raw
    )


def dilate(
    disp: np.ndarray,
    disp_min: int,
    disp_max: int,
    dilate_disp: int = 7,
    dilate_plane: int = 3,
    dilate_plane_up: int | None = None,
    raw: Callable[[], np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The search interval [lo, hi] (inclusive, ``interval_dtype``) around a disparity map of
    the same level (float32, NaN where it has none; overwritten): [min - dilate_disp, max +
    dilate_disp] over a (2 * dilate_plane + 1)^2 neighbourhood, clipped to [disp_min, disp_max];
    with ``dilate_plane_up`` the maximum is taken over its own (2 * dilate_plane_up + 1)^2
    neighbourhood, and with ``raw`` over the disparities it gives too (made only when the lower
    bound is done, to hold fewer maps at once). Pixels with no value around (isolated valid
    pixels along nodata borders) take the interval of the nearest pixel that has one; only a map
    with no value at all gives the whole range. What the matcher's levels and the fusion
    classifier's training samples (``training.fusion.samples``) both use."""
    up = disp
    del disp  # the only reference left is ``up``, freed once the bounds are taken
    size = 2 * dilate_plane + 1
    missing = np.isnan(up)
    up[missing] = np.inf
    low = minimum_filter(up, size=size, mode="nearest")
    up[missing] = -np.inf
    del missing
    if raw is not None:  # the coarse level's own winners where its fill replaced them
        np.fmax(up, raw(), out=up)
    size_up = size if dilate_plane_up is None else 2 * dilate_plane_up + 1
    high = maximum_filter(up, size=size_up, mode="nearest")
    del up
    none = np.isinf(low)
    if none.all():
        low[:] = disp_min
        high[:] = disp_max
    elif none.any():
        iy, ix = distance_transform_edt(none, return_distances=False, return_indices=True)
        low[none] = low[iy[none], ix[none]]
        high[none] = high[iy[none], ix[none]]
        del iy, ix
    del none
    dtype = interval_dtype(disp_min, disp_max)
    bounds = []
    for value, rounding, shift in ((low, np.floor, -dilate_disp), (high, np.ceil, dilate_disp)):
        rounding(value, out=value)
        value += shift
        np.clip(value, disp_min, disp_max, out=value)
        bounds.append(value.astype(dtype))
    return bounds[0], bounds[1]
