"""Birchfield and Tomasi's sampling-insensitive pixel dissimilarity, as a banded cost.

A window cost (NCC, census) at a pixel beside a depth jump reads the other surface too, and
near the jump it prefers the nearer surface's disparity (foreground fattening). A one-pixel cost
reads nothing around: BT(x, d) = min over both views of max(0, I(x) - Jmax, Jmin - I(x)), with
Jmin, Jmax the extremes of the other view's grey at its pixel and half a pixel either side
(linear interpolation; Birchfield and Tomasi, PAMI 1998), so a sub-pixel shift costs nothing.
cost = min(1, BT / ``BT_SCALE``) on grey in 0..1. Noisy on its own; the fusion classifier weighs
it against the window costs (``FusionSpec.bt``). A cell is a candidate only when its right
pixel x - d is inside the right image and both pixels are valid.
"""

from __future__ import annotations

import numpy as np

from service.pipeline.matching_cost.window import WindowCost

#: grey difference (images in 0..1) at which the cost saturates at 1
BT_SCALE = np.float32(0.25)


def half_pixel_range(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(min, max) per pixel of an image's grey at the pixel and half a pixel left and right of
    it (linear interpolation; the image's edge pixels repeat), float32."""
    img = np.asarray(image, np.float32)
    left = np.empty_like(img)
    right = np.empty_like(img)
    left[:, 1:] = 0.5 * (img[:, 1:] + img[:, :-1])
    left[:, 0] = img[:, 0]
    right[:, :-1] = 0.5 * (img[:, :-1] + img[:, 1:])
    right[:, -1] = img[:, -1]
    lo = np.minimum(np.minimum(left, right), img)
    hi = np.maximum(np.maximum(left, right), img)
    return lo, hi


class BirchfieldTomasi(WindowCost):
    """The symmetric BT dissimilarity of one row strip at a time."""

    name = "bt"
    #: the strip's grey, half-pixel minimum and maximum of both views, and one box's two
    #: directions (bytes per pixel)
    bytes_per_pixel = 2 * 3 * 4 + 3 * 4

    def __init__(self) -> None:
        self.shape: tuple[int, int] | None = None

    def mirror(self) -> BirchfieldTomasi:
        return BirchfieldTomasi()

    def _strip(self, r0: int, r1: int) -> None:
        assert self.shape is not None, "prepare() first"
        self.grey_l = np.asarray(self.left[r0:r1], np.float32)
        self.grey_r = np.asarray(self.right[r0:r1], np.float32)
        self.min_l, self.max_l = half_pixel_range(self.grey_l)
        self.min_r, self.max_r = half_pixel_range(self.grey_r)

    compiled_blocks = True

    def _kernel_block(
        self, cost: np.ndarray, y0: int, b0: int, off: int, lo: np.ndarray, hi: np.ndarray, valid
    ) -> None:
        from service.pipeline.kernels.window import bt_block

        bt_block(  # type: ignore[call-arg] # numba dispatchers are typed as taking few arguments
            cost, y0, b0, off, lo, hi, *valid, self.grey_l, self.grey_r,
            self.min_l, self.max_l, self.min_r, self.max_r, BT_SCALE,
        )  # fmt: skip

    def _kernel_banded(self, cost: np.ndarray, y0: int, lo: np.ndarray, hi: np.ndarray, valid) -> None:
        from service.pipeline.kernels.window import bt_banded

        bt_banded(  # type: ignore[call-arg] # numba dispatchers are typed as taking few arguments
            cost, y0, lo, hi, *valid, self.grey_l, self.grey_r,
            self.min_l, self.max_l, self.min_r, self.max_r, BT_SCALE,
        )  # fmt: skip

    def _box(self, ra: int, rb: int, x0: int, x1: int, d: int, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """min(1, BT / BT_SCALE) of the box's cells, BT the smaller of both directions."""
        il = self.grey_l[ra:rb, x0:x1]
        ir = self.grey_r[ra:rb, x0 - d : x1 - d]
        a = np.maximum(il - self.max_r[ra:rb, x0 - d : x1 - d], self.min_r[ra:rb, x0 - d : x1 - d] - il)
        b = np.maximum(ir - self.max_l[ra:rb, x0:x1], self.min_l[ra:rb, x0:x1] - ir)
        np.minimum(a, b, out=a)
        np.maximum(a, 0.0, out=a)
        a /= BT_SCALE
        np.minimum(a, 1.0, out=a)
        return a, ok
