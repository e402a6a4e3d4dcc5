"""Zero-mean normalised cross-correlation on a square window, as a banded cost.

cost = (1 - ncc) / 2 in [0, 1]. Window statistics use reflected borders; a cell is a
candidate only when its right pixel x - d is inside the right image and valid.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import uniform_filter

from service.pipeline.matching_cost.base import MatchingCost
from service.pipeline.volume import INVALID, BandedVolume


class ZeroMeanNCC(MatchingCost):
    name = "ncc"

    def __init__(self, window: int = 7, eps: float = 1e-5) -> None:
        if window < 1 or window % 2 == 0:
            raise ValueError("NCC window must be odd and positive")
        self.window = window
        self.eps = np.float32(eps)

    def prepare(self, left, right, left_valid, right_valid) -> None:
        w = self.window
        self.left = left.astype(np.float32, copy=False)
        self.right = right.astype(np.float32, copy=False)
        self.left_valid = left_valid
        self.right_valid = right_valid
        self.mean_l = uniform_filter(self.left, w, mode="reflect")
        self.mean_r = uniform_filter(self.right, w, mode="reflect")
        var_l = uniform_filter(self.left * self.left, w, mode="reflect") - self.mean_l**2
        var_r = uniform_filter(self.right * self.right, w, mode="reflect") - self.mean_r**2
        self.std_l = np.sqrt(np.maximum(var_l, 0) + self.eps)
        self.std_r = np.sqrt(np.maximum(var_r, 0) + self.eps)

    def volume(self, rows: slice, lo: np.ndarray, hi: np.ndarray) -> BandedVolume:
        h_img, w_img = self.left.shape
        r0, r1 = rows.start, rows.stop
        half = self.window // 2
        e0, e1 = max(0, r0 - half), min(h_img, r1 + half)
        crop = slice(r0 - e0, r0 - e0 + (r1 - r0))
        vol = BandedVolume.from_intervals(lo, hi)
        n, w, k = vol.shape
        # A trash cell at index k takes the writes of non-candidates.
        buf = np.full((n, w, k + 1), INVALID, np.float32)
        left_ext = self.left[e0:e1]
        mean_l = self.mean_l[r0:r1]
        std_l = self.std_l[r0:r1]
        left_ok = self.left_valid[r0:r1]
        have = hi >= lo
        if not have.any():
            return vol
        d_lo = int(lo[have].min())
        d_hi = int(hi[have].max())
        prod = np.empty_like(left_ext)
        idx = np.empty((n, w), np.int32)
        for d in range(d_lo, d_hi + 1):
            # Right pixel x - d: columns [x0, x1) of the left have it inside the image.
            x0, x1 = max(0, d), min(w_img, w_img + d)
            if x0 >= x1:
                continue
            prod.fill(0)
            np.multiply(left_ext[:, x0:x1], self.right[e0:e1, x0 - d : x1 - d], out=prod[:, x0:x1])
            cross = uniform_filter(prod, self.window, mode="reflect")[crop]
            mr = np.zeros((n, w), np.float32)
            sr = np.ones((n, w), np.float32)
            mr[:, x0:x1] = self.mean_r[r0:r1, x0 - d : x1 - d]
            sr[:, x0:x1] = self.std_r[r0:r1, x0 - d : x1 - d]
            ncc = (cross - mean_l * mr) / (std_l * sr)
            np.clip(ncc, -1.0, 1.0, out=ncc)
            cost = (1.0 - ncc) * np.float32(0.5)
            ok = (lo <= d) & (d <= hi) & left_ok
            inside = np.zeros((n, w), bool)
            inside[:, x0:x1] = self.right_valid[r0:r1, x0 - d : x1 - d]
            ok &= inside
            np.subtract(d, vol.offset, out=idx)
            idx[~ok] = k
            np.put_along_axis(buf, idx[:, :, None], cost[:, :, None], axis=2)
        vol.cost = np.ascontiguousarray(buf[:, :, :k])
        return vol
