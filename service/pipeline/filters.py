"""Median filter on disparity maps that may hold NaN (nodata)."""

from __future__ import annotations

import numpy as np
from scipy.ndimage import maximum_filter, median_filter


def median(disp: np.ndarray, size: int = 3) -> np.ndarray:
    """size x size median; pixels with NaN in their window keep their own value."""
    if size <= 1:
        return disp
    nan = np.isnan(disp)
    filtered = median_filter(np.where(nan, 0, disp), size=size, mode="nearest")
    near_nan = maximum_filter(nan, size=size, mode="nearest")
    return np.where(near_nan, disp, filtered).astype(np.float32)
