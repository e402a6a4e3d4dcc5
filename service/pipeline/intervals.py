"""Disparity intervals from one pyramid level to the next (MicMac's DilatAlti / DilatPlani)."""

from __future__ import annotations

import numpy as np
from scipy.ndimage import distance_transform_edt, maximum_filter, minimum_filter


def upsample_disparity(disp: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Disparity of a level 1/2^(k+1) brought to level 1/2^k: nearest x2 in the plane, values x2."""
    up = np.repeat(np.repeat(disp, 2, axis=0), 2, axis=1)[: shape[0], : shape[1]]
    if up.shape != shape:
        up = np.pad(up, ((0, shape[0] - up.shape[0]), (0, shape[1] - up.shape[1])), mode="edge")
    return (2.0 * up).astype(np.float32)


def propagate(
    coarse_disp: np.ndarray,
    shape: tuple[int, int],
    disp_min: int,
    disp_max: int,
    dilate_disp: int = 7,
    dilate_plane: int = 3,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel search interval [lo, hi] (int32, inclusive) at the finer level.

    The coarse disparity (NaN where it has none) is upsampled x2, then the interval is
    [min - dilate_disp, max + dilate_disp] over a (2 * dilate_plane + 1)^2 neighbourhood,
    clipped to [disp_min, disp_max]. Pixels with no coarse value around (isolated valid pixels
    along nodata borders) take the interval of the nearest pixel that has one; only a level
    with no coarse value at all gets the whole range.
    """
    up = upsample_disparity(coarse_disp, shape)
    size = 2 * dilate_plane + 1
    missing = np.isnan(up)
    low = minimum_filter(np.where(missing, np.inf, up), size=size, mode="nearest")
    high = maximum_filter(np.where(missing, -np.inf, up), size=size, mode="nearest")
    none = ~np.isfinite(low)
    if none.all():
        low[:] = disp_min
        high[:] = disp_max
    elif none.any():
        iy, ix = distance_transform_edt(none, return_distances=False, return_indices=True)
        low = low[iy, ix]
        high = high[iy, ix]
    lo = np.floor(low).astype(np.int32) - dilate_disp
    hi = np.ceil(high).astype(np.int32) + dilate_disp
    np.clip(lo, disp_min, disp_max, out=lo)
    np.clip(hi, disp_min, disp_max, out=hi)
    return lo, hi
