"""Banded cost volumes.

A banded volume stores, for each pixel (y, x), the costs of the disparities
``offset[y, x] + k`` for ``k`` in ``0 .. K-1``: an array ``cost`` of shape (H, W, K),
float32, and ``offset`` of shape (H, W), int32. Disparity sign: left (x, y) matches
right (x - d, y). A dense volume over a global range [dmin, dmax] is the special case
``offset == dmin`` everywhere and ``K == dmax - dmin + 1``.

Cells that are not candidates (outside the pixel's interval, outside the right image,
nodata) hold ``INVALID``, a large finite value: SGM treats it as +infinity without
the inf - inf pitfalls, and winner-take-all never picks it while a valid cell exists.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

INVALID = np.float32(1e30)
#: Any cost at or above this is a non-candidate (aggregation adds up to 8 INVALIDs).
INVALID_THRESHOLD = np.float32(1e29)


@dataclass
class BandedVolume:
    """Costs (H, W, K) float32 for disparities offset[y, x] + k (pixels, left-to-right sign)."""

    cost: np.ndarray
    offset: np.ndarray

    def __post_init__(self) -> None:
        if self.cost.ndim != 3 or self.offset.shape != self.cost.shape[:2]:
            raise ValueError("cost must be (H, W, K) and offset (H, W)")
        if self.cost.dtype != np.float32:
            raise ValueError("cost must be float32")
        self.offset = self.offset.astype(np.int32, copy=False)

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.cost.shape

    @property
    def band(self) -> int:
        return self.cost.shape[2]

    @classmethod
    def from_intervals(cls, lo: np.ndarray, hi: np.ndarray) -> BandedVolume:
        """An INVALID volume whose band covers [lo, hi] (inclusive, pixels) at each pixel.

        Pixels with lo > hi get an empty interval (all cells stay INVALID).
        """
        lo = lo.astype(np.int32)
        hi = hi.astype(np.int32)
        width = hi - lo + 1
        band = int(max(1, width.max(initial=1)))
        return cls(np.full((*lo.shape, band), INVALID, np.float32), lo)
