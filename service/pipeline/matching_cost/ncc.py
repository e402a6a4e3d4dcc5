"""Zero-mean normalised cross-correlation on a square window, as a banded cost.

cost = (1 - ncc) / 2 in [0, 1]. Window statistics use reflected borders and are computed per
row strip; a cell is a candidate only when its right pixel x - d is inside the right image and
valid. Where either window reaches nodata, the statistics are taken over the pixel pairs valid
in both windows only (a cell with fewer than a third of its window valid is no candidate).
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import minimum_filter, uniform_filter

from service.pipeline.kernels import compiled
from service.pipeline.matching_cost.window import WindowCost


def symmetric_index(idx: np.ndarray, n: int) -> np.ndarray:
    """Indices into 0 .. n-1 with symmetric borders (NumPy's ``symmetric`` pad, SciPy's
    ``reflect``: d c b a | a b c d | d c b a)."""
    period = 2 * n
    idx = np.mod(idx, period)
    return np.where(idx >= n, period - 1 - idx, idx)


class ZeroMeanNCC(WindowCost):
    """Zero-mean NCC whose window statistics are computed per row strip (only the strip's rows
    and their window margins are held), so the level costs no whole-image arrays of its own."""

    name = "ncc"
    #: the strip's padded images, window means and standard deviations, float32 (bytes per pixel)
    bytes_per_pixel = 8 * 4

    def __init__(self, window: int = 7, eps: float = 1e-5) -> None:
        if window < 1 or window % 2 == 0:
            raise ValueError("NCC window must be odd and positive")
        self.window = window
        self.eps = np.float32(eps)
        self.shape: tuple[int, int] | None = None

    def mirror(self) -> ZeroMeanNCC:
        return ZeroMeanNCC(self.window, float(self.eps))

    def _strip(self, r0: int, r1: int) -> None:
        """Padded images (rows r0 - half .. r1 + half, columns padded by half) and window
        statistics (rows r0 .. r1) of one strip, with the image's symmetric borders."""
        assert self.shape is not None, "prepare() first"
        h = self.shape[0]
        w, half = self.window, self.window // 2
        rows = symmetric_index(np.arange(r0 - half, r1 + half), h)
        out = []
        for image in (self.left, self.right):
            slab = np.asarray(image[rows], np.float32)
            pad = np.pad(slab, ((0, 0), (half, half)), mode="symmetric")
            if compiled(self.kernels):  # the same statistics (``kernels.window.ncc_window_stats``)
                from service.pipeline.kernels.window import ncc_window_stats

                mean = np.empty((r1 - r0, slab.shape[1]), np.float32)
                std = np.empty_like(mean)
                ncc_window_stats(pad, w, self.eps, mean, std)
                out.append((pad, mean, std))
                continue
            mean = uniform_filter(slab, w, mode="reflect")
            var = uniform_filter(slab * slab, w, mode="reflect") - mean**2
            std = np.sqrt(np.maximum(var, 0) + self.eps)
            out.append((pad, mean[half : half + r1 - r0], std[half : half + r1 - r0]))
        (self.left_pad, self.mean_l, self.std_l), (self.right_pad, self.mean_r, self.std_r) = out
        if not self.all_valid:
            masks = []
            for valid in (self.left_valid, self.right_valid):
                slab = np.asarray(valid[rows], bool)
                full = minimum_filter(slab, w, mode="reflect")[half : half + r1 - r0]
                masks.append((np.pad(slab, ((0, 0), (half, half)), mode="symmetric").astype(np.float32), full))
            (self.valid_l_pad, self.full_l), (self.valid_r_pad, self.full_r) = masks

    compiled_blocks = True

    def _stats(self) -> tuple:
        """The strip's arrays the compiled kernels read (``kernels.window.ncc_block``)."""
        c = np.ascontiguousarray
        if self.all_valid:
            none, never = np.empty((0, 0), np.float32), np.empty((0, 0), bool)
            masks = (none, none, never, never)
        else:
            masks = (c(self.valid_l_pad), c(self.valid_r_pad), c(self.full_l), c(self.full_r))
        arrays = (self.left_pad, self.right_pad, self.mean_l, self.mean_r, self.std_l, self.std_r)
        return (*(c(a, np.float32) for a in arrays), *masks)

    def _limits(self) -> tuple[np.float32, np.float32]:
        """The window's pairs and the fewest valid ones a masked cell needs, as ``_masked``
        compares them (float32)."""
        ww = self.window * self.window
        return np.float32(ww), np.float32(max(3.0, ww / 3.0))

    def _kernel_block(
        self, cost: np.ndarray, y0: int, b0: int, off: int, lo: np.ndarray, hi: np.ndarray, valid
    ) -> None:
        from service.pipeline.kernels.window import ncc_block

        ncc_block(cost, y0, b0, off, lo, hi, *valid, self._stats(), self.window, self.eps, *self._limits())  # type: ignore[call-arg]

    def _kernel_banded(self, cost: np.ndarray, y0: int, lo: np.ndarray, hi: np.ndarray, valid) -> None:
        from service.pipeline.kernels.window import ncc_banded

        ncc_banded(cost, y0, lo, hi, *valid, self._stats(), self.window, self.eps, *self._limits())  # type: ignore[call-arg]

    def _masked(self, ra: int, rb: int, x0: int, x1: int, d: int) -> tuple[np.ndarray, np.ndarray]:
        """NCC cost over the pixels valid in both windows, and whether enough of them are
        (at least a third of the window), for the box of strip rows [ra, rb) and columns [x0, x1)."""
        w, half = self.window, self.window // 2
        sl_l = (slice(ra, rb + 2 * half), slice(x0, x1 + 2 * half))
        sl_r = (slice(ra, rb + 2 * half), slice(x0 - d, x1 - d + 2 * half))
        both = self.valid_l_pad[sl_l] * self.valid_r_pad[sl_r]
        lp, rp = self.left_pad[sl_l] * both, self.right_pad[sl_r] * both
        crop = (slice(half, half + rb - ra), slice(half, half + x1 - x0))

        def mean(a: np.ndarray) -> np.ndarray:
            return uniform_filter(a, w, mode="constant")[crop]

        n = mean(both)
        safe = np.maximum(n, np.float32(1e-6))
        ml, mr = mean(lp) / safe, mean(rp) / safe
        var_l = mean(lp * self.left_pad[sl_l]) / safe - ml * ml
        var_r = mean(rp * self.right_pad[sl_r]) / safe - mr * mr
        cov = mean(lp * self.right_pad[sl_r]) / safe - ml * mr
        ncc = cov / np.sqrt((np.maximum(var_l, 0) + self.eps) * (np.maximum(var_r, 0) + self.eps))
        np.clip(ncc, -1.0, 1.0, out=ncc)
        ww, enough = self._limits()
        return ((1.0 - ncc) * np.float32(0.5)).astype(np.float32), n * ww >= enough

    def _box(self, ra: int, rb: int, x0: int, x1: int, d: int, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """NCC costs of the box; where a window reaches nodata, over the valid pairs only."""
        half = self.window // 2
        prod = (
            self.left_pad[ra : rb + 2 * half, x0 : x1 + 2 * half]
            * self.right_pad[ra : rb + 2 * half, x0 - d : x1 - d + 2 * half]
        )
        cross = uniform_filter(prod, self.window, mode="constant")[half : half + rb - ra, half : half + x1 - x0]
        cross -= self.mean_l[ra:rb, x0:x1] * self.mean_r[ra:rb, x0 - d : x1 - d]
        cross /= self.std_l[ra:rb, x0:x1] * self.std_r[ra:rb, x0 - d : x1 - d]
        np.clip(cross, -1.0, 1.0, out=cross)
        cost = (1.0 - cross) * np.float32(0.5)
        if not self.all_valid:  # windows that reach nodata: statistics over the valid pairs only
            partial = ok & ~(self.full_l[ra:rb, x0:x1] & self.full_r[ra:rb, x0 - d : x1 - d])
            if partial.any():
                masked, enough = self._masked(ra, rb, x0, x1, d)
                cost = np.where(partial, masked, cost)
                ok &= ~partial | enough
        return cost, ok
