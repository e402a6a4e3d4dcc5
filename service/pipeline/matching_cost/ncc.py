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

    def mirror(self) -> ZeroMeanNCC:
        return ZeroMeanNCC(self.window, float(self.eps))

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

    #: columns per block: each block loops only over its own disparities, on the bounding
    #: box of the pixels that need each one, so the work follows the band, not the range
    block = 128

    def volume(self, rows: slice, lo: np.ndarray, hi: np.ndarray) -> BandedVolume:
        vol = BandedVolume.from_intervals(lo, hi)
        n, w, k = vol.shape
        # A trash cell at index k takes the writes of non-candidates.
        buf = np.full((n, w, k + 1), INVALID, np.float32)
        for c0 in range(0, w, self.block):
            c1 = min(w, c0 + self.block)
            self._fill_block(buf, rows.start, c0, lo[:, c0:c1], hi[:, c0:c1], vol.offset[:, c0:c1])
        vol.cost = np.ascontiguousarray(buf[:, :, :k])
        return vol

    def _fill_block(self, buf, r0: int, c0: int, lo: np.ndarray, hi: np.ndarray, offset: np.ndarray) -> None:
        """Costs of columns [c0, c0 + lo.shape[1]) of the strip starting at image row r0."""
        h_img, w_img = self.shape
        half = self.window // 2
        k = buf.shape[2] - 1
        have = hi >= lo
        if not have.any():
            return
        for d in range(int(lo[have].min()), int(hi[have].max()) + 1):
            need = have & (lo <= d) & (d <= hi)
            rows_any = np.flatnonzero(need.any(axis=1))
            cols_any = np.flatnonzero(need.any(axis=0))
            if rows_any.size == 0:
                continue
            ra, rb = int(rows_any[0]), int(rows_any[-1]) + 1
            # image columns of the box, narrowed to those whose right pixel x - d exists
            x0 = max(c0 + int(cols_any[0]), d)
            x1 = min(c0 + int(cols_any[-1]) + 1, w_img + d)
            if x0 >= x1:
                continue
            ya, yb = r0 + ra, r0 + rb
            prod = (
                self.left_pad[ya : yb + 2 * half, x0 : x1 + 2 * half]
                * self.right_pad[ya : yb + 2 * half, x0 - d : x1 - d + 2 * half]
            )
            cross = uniform_filter(prod, self.window, mode="constant")[half : half + rb - ra, half : half + x1 - x0]
            cross -= self.mean_l[ya:yb, x0:x1] * self.mean_r[ya:yb, x0 - d : x1 - d]
            cross /= self.std_l[ya:yb, x0:x1] * self.std_r[ya:yb, x0 - d : x1 - d]
            np.clip(cross, -1.0, 1.0, out=cross)
            cost = (1.0 - cross) * np.float32(0.5)
            la, lb = x0 - c0, x1 - c0  # block-local columns
            ok = need[ra:rb, la:lb] & self.left_valid[ya:yb, x0:x1] & self.right_valid[ya:yb, x0 - d : x1 - d]
            idx = d - offset[ra:rb, la:lb]
            idx[~ok] = k
            np.put_along_axis(buf[ra:rb, x0:x1], idx[:, :, None], cost[:, :, None], axis=2)
