"""Census transform on a square window, compared by Hamming distance, as a banded cost.

Each pixel's code has one bit per other pixel of its window: set where that pixel is darker
than the centre (Zabih and Woodfill, ECCV 1994). cost = Hamming(code_left(x), code_right(x - d))
/ bits, in [0, 1]. It depends only on the order of grey values, so any monotonic change of
either image's tones leaves it unchanged (Hirschmueller and Scharstein, PAMI 2009, measured it
the most robust of the costs they compared). Codes use the image's symmetric borders and are
computed per row strip; a cell is a candidate only when its right pixel x - d is inside the
right image and both pixels are valid. Where either window reaches nodata, the distance counts
only the bits whose neighbour is valid in both windows (a cell with fewer than a third of them is
no candidate), so the values under nodata never reach the cost.
"""

from __future__ import annotations

import numpy as np

from service.pipeline.kernels import compiled
from service.pipeline.matching_cost.ncc import symmetric_index
from service.pipeline.matching_cost.window import WindowCost

#: widest window whose code fits in 64 bits
MAX_WINDOW = 7


def check_window(window: int) -> int:
    """``window`` if it is a census window (odd, 3 to ``MAX_WINDOW`` px), else ValueError."""
    if window < 3 or window % 2 == 0 or window > MAX_WINDOW:
        raise ValueError(f"census windows must be odd, 3 to {MAX_WINDOW} px, not {window}")
    return window


class Census(WindowCost):
    """Census codes of one row strip at a time (uint64 per pixel and view)."""

    name = "census"
    #: the strip's codes of both views (uint64), their valid-neighbour codes where there is nodata,
    #: and one box's XOR, common valid bits and two counts (bytes per pixel)
    bytes_per_pixel = 2 * 8 + 2 * 8 + 2 * 8 + 2 * 4

    def __init__(self, window: int = 5) -> None:
        self.window = check_window(window)
        self.bits = window * window - 1
        self.scale = np.float32(1.0 / self.bits)
        self.shape: tuple[int, int] | None = None

    def mirror(self) -> Census:
        return Census(self.window)

    def _neighbours(self, image: np.ndarray, r0: int, r1: int):
        """(centre, [neighbour]) views of rows [r0, r1) with the image's symmetric borders, the
        neighbours in bit order."""
        h, w = image.shape
        half = self.window // 2
        rows = symmetric_index(np.arange(r0 - half, r1 + half), h)
        cols = symmetric_index(np.arange(-half, w + half), w)
        slab = np.asarray(image)[np.ix_(rows, cols)]
        n = r1 - r0
        offsets = [(dy, dx) for dy in range(self.window) for dx in range(self.window) if (dy, dx) != (half, half)]
        return slab[half : half + n, half : half + w], [slab[dy : dy + n, dx : dx + w] for dy, dx in offsets]

    @staticmethod
    def _pack(bits) -> np.ndarray:
        """uint64 codes whose bit k is set where the k-th boolean array of ``bits`` is true."""
        code: np.ndarray | None = None
        bit = np.uint64(1)
        for k, b in enumerate(bits):
            if code is None:
                code = np.zeros(b.shape, np.uint64)
            code[b] |= bit << np.uint64(k)
        assert code is not None
        return code

    def codes(self, image: np.ndarray, r0: int, r1: int) -> np.ndarray:
        """(r1 - r0, W) uint64 census codes of image rows [r0, r1)."""
        if compiled(self.kernels):
            return self._kernel_codes(np.asarray(image, np.float32), r0, r1, False)
        centre, neighbours = self._neighbours(np.asarray(image, np.float32), r0, r1)
        return self._pack(nb < centre for nb in neighbours)

    def valid_codes(self, valid: np.ndarray, r0: int, r1: int) -> np.ndarray:
        """(r1 - r0, W) uint64 codes with the bits set whose neighbour is valid, in the bit order
        of ``codes``."""
        if compiled(self.kernels):
            return self._kernel_codes(np.asarray(valid, bool), r0, r1, True)
        return self._pack(self._neighbours(np.asarray(valid, bool), r0, r1)[1])

    def _kernel_codes(self, image: np.ndarray, r0: int, r1: int, mask: bool) -> np.ndarray:
        """``codes`` (or, with ``mask``, ``valid_codes``) by the compiled kernel: the same bits. The
        image in its own layout (a mirrored view's is reversed): no whole-level copy per strip."""
        from service.pipeline.kernels.window import census_codes

        out = np.empty((r1 - r0, image.shape[1]), np.uint64)
        census_codes(image, r0, r1, self.window, mask, out)
        return out

    def _strip(self, r0: int, r1: int) -> None:
        assert self.shape is not None, "prepare() first"
        self.code_l = self.codes(self.left, r0, r1)
        self.code_r = self.codes(self.right, r0, r1)
        if not self.all_valid:
            self.valid_l = self.valid_codes(self.left_valid, r0, r1)
            self.valid_r = self.valid_codes(self.right_valid, r0, r1)

    compiled_blocks = True

    def _kernel_block(
        self, cost: np.ndarray, y0: int, b0: int, off: int, lo: np.ndarray, hi: np.ndarray, valid
    ) -> None:
        from service.pipeline.kernels.window import census_block

        none = np.empty((0, 0), np.uint64)
        census_block(  # type: ignore[call-arg] # numba dispatchers are typed as taking few arguments
            cost, y0, b0, off, lo, hi, *valid,
            self.code_l, self.code_r,
            none if self.all_valid else self.valid_l, none if self.all_valid else self.valid_r,
            self.scale, self.bits / 3,
        )  # fmt: skip

    def _kernel_banded(self, cost: np.ndarray, y0: int, lo: np.ndarray, hi: np.ndarray, valid) -> None:
        from service.pipeline.kernels.window import census_banded

        none = np.empty((0, 0), np.uint64)
        census_banded(  # type: ignore[call-arg] # numba dispatchers are typed as taking few arguments
            cost, y0, lo, hi, *valid,
            self.code_l, self.code_r,
            none if self.all_valid else self.valid_l, none if self.all_valid else self.valid_r,
            self.scale, self.bits / 3,
        )  # fmt: skip

    def _box(self, ra: int, rb: int, x0: int, x1: int, d: int, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised Hamming distances of the box's codes; where a window reaches nodata, over
        the bits valid in both windows only."""
        diff = np.bitwise_xor(self.code_l[ra:rb, x0:x1], self.code_r[ra:rb, x0 - d : x1 - d])
        if self.all_valid:
            cost = np.bitwise_count(diff).astype(np.float32)
            cost *= self.scale
            return cost, ok
        both = np.bitwise_and(self.valid_l[ra:rb, x0:x1], self.valid_r[ra:rb, x0 - d : x1 - d])
        count = np.bitwise_count(both).astype(np.float32)
        cost = np.bitwise_count(np.bitwise_and(diff, both, out=diff)).astype(np.float32)
        cost /= np.maximum(count, np.float32(1))
        return cost, ok & (count >= self.bits / 3)
