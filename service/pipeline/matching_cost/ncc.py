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
        w, half = self.window, self.window // 2
        left = left.astype(np.float32, copy=False)
        right = right.astype(np.float32, copy=False)
        # Windows read mirrored borders; the padded copies make every window exact.
        self.left_pad = np.pad(left, half, mode="symmetric")
        self.right_pad = np.pad(right, half, mode="symmetric")
        self.shape = left.shape
        self.left_valid = left_valid
        self.right_valid = right_valid
        self.mean_l = uniform_filter(left, w, mode="reflect")
        self.mean_r = uniform_filter(right, w, mode="reflect")
        var_l = uniform_filter(left * left, w, mode="reflect") - self.mean_l**2
        var_r = uniform_filter(right * right, w, mode="reflect") - self.mean_r**2
        self.std_l = np.sqrt(np.maximum(var_l, 0) + self.eps)
        self.std_r = np.sqrt(np.maximum(var_r, 0) + self.eps)

    def volume(self, rows: slice, lo: np.ndarray, hi: np.ndarray) -> BandedVolume:
        h_img, w_img = self.shape
        half = self.window // 2
        r0, r1 = rows.start, rows.stop
        vol = BandedVolume.from_intervals(lo, hi)
        n, w, k = vol.shape
        have = hi >= lo
        if not have.any():
            return vol
        # A trash cell at index k takes the writes of non-candidates.
        buf = np.full((n, w, k + 1), INVALID, np.float32)
        left_pad = self.left_pad[r0 : r1 + 2 * half]
        right_pad = self.right_pad[r0 : r1 + 2 * half]
        wp = w_img + 2 * half
        inner = (slice(half, half + n), slice(half, half + w))
        mean_l = self.mean_l[r0:r1]
        std_l = self.std_l[r0:r1]
        left_ok = self.left_valid[r0:r1]
        prod = np.empty_like(left_pad)
        idx = np.empty((n, w), np.int32)
        mr = np.empty((n, w), np.float32)
        sr = np.empty((n, w), np.float32)
        inside = np.empty((n, w), bool)
        for d in range(int(lo[have].min()), int(hi[have].max()) + 1):
            # Centres x whose right pixel x - d is inside the image: [x0, x1).
            x0, x1 = max(0, d), min(w_img, w_img + d)
            if x0 >= x1:
                continue
            p0, p1 = max(0, d), min(wp, wp + d)  # the same in padded coordinates
            prod[:, :p0] = 0
            prod[:, p1:] = 0
            np.multiply(left_pad[:, p0:p1], right_pad[:, p0 - d : p1 - d], out=prod[:, p0:p1])
            cross = uniform_filter(prod, self.window, mode="constant")[inner]
            mr.fill(0)
            sr.fill(1)
            inside.fill(False)
            mr[:, x0:x1] = self.mean_r[r0:r1, x0 - d : x1 - d]
            sr[:, x0:x1] = self.std_r[r0:r1, x0 - d : x1 - d]
            inside[:, x0:x1] = self.right_valid[r0:r1, x0 - d : x1 - d]
            cross -= mean_l * mr
            cross /= std_l * sr
            np.clip(cross, -1.0, 1.0, out=cross)
            cost = (1.0 - cross) * np.float32(0.5)
            ok = (lo <= d) & (d <= hi) & left_ok & inside
            np.subtract(d, vol.offset, out=idx)
            idx[~ok] = k
            np.put_along_axis(buf, idx[:, :, None], cost[:, :, None], axis=2)
        vol.cost = np.ascontiguousarray(buf[:, :, :k])
        return vol
