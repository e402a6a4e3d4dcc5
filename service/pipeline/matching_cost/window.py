"""Window costs: a hand-crafted cost computed one disparity at a time on row strips.

A ``WindowCost`` holds one row strip's window data at a time (``_strip``) and fills the strip's
row blocks (``volume.RowBlock``) disparity by disparity, each on the bounding box of the pixels
whose interval holds that disparity (``_box``), so the work follows the band, not the range. A
cell is a candidate only when its right pixel x - d is inside the right image and both pixels
are valid.
"""

from __future__ import annotations

from abc import abstractmethod

import numpy as np

from service.pipeline.kernels import compiled
from service.pipeline.matching_cost.base import MatchingCost
from service.pipeline.volume import INVALID, BandedVolume, RowBlock, banded_layout, block_spans


class WindowCost(MatchingCost):
    """A cost whose value at (y, x, d) reads a small window of both images around (y, x) and
    (y, x - d); subclasses give the strip's window data and one disparity's costs on a box."""

    #: columns per block: each block loops only over its own disparities, on the bounding
    #: box of the pixels that need each one
    block = 128

    def prepare(self, left, right, left_valid, right_valid) -> None:
        self.left = left
        self.right = right
        self.shape: tuple[int, int] | None = left.shape
        self.left_valid = left_valid
        self.right_valid = right_valid
        #: no nodata in either view: every window is whole
        self.all_valid = bool(left_valid.all() and right_valid.all())

    @abstractmethod
    def _strip(self, r0: int, r1: int) -> None:
        """Compute and hold what ``_box`` reads for image rows [r0, r1)."""

    @abstractmethod
    def _box(self, ra: int, rb: int, x0: int, x1: int, d: int, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(costs float32, candidates bool) of strip rows [ra, rb) and image columns [x0, x1) at
        disparity ``d`` (x0 >= d); ``ok`` marks the cells wanted whose two pixels are valid."""

    def volume(self, rows: slice, lo: np.ndarray, hi: np.ndarray) -> BandedVolume:
        """The costs on the banded layout: written there cell by cell by the compiled kernel
        (``_kernel_banded``), else the row blocks' (``blocks``) moved there: filling blocks,
        whose disparities are slices, costs NumPy less than writing cells one by one."""
        if not (self.compiled_blocks and compiled(self.kernels)):
            return BandedVolume.from_blocks(self.blocks(rows, lo, hi), lo, hi, self.kernels)
        self._strip(rows.start, rows.stop)
        offset, band = banded_layout(lo, hi)
        cost = np.empty((*lo.shape, band), np.float32)
        valid = (np.asarray(self.left_valid, bool), np.asarray(self.right_valid, bool))
        self._kernel_banded(cost, rows.start, offset, np.ascontiguousarray(hi, np.int32), valid)
        return BandedVolume(cost, offset)

    #: a compiled kernel fills whole blocks (``_kernel_block``) when the numba kernels run
    compiled_blocks = False

    def _kernel_block(
        self, cost: np.ndarray, y0: int, b0: int, off: int, lo: np.ndarray, hi: np.ndarray, valid
    ) -> None:
        """Fill one block (``RowBlock.cost``, strip rows from ``b0``, band offset ``off``) of the
        strip starting at image row ``y0`` with the compiled kernel, every cell written; ``valid``:
        both views' masks (whole level)."""
        raise NotImplementedError

    def _kernel_banded(self, cost: np.ndarray, y0: int, lo: np.ndarray, hi: np.ndarray, valid) -> None:
        """``_kernel_block`` on the banded layout: ``cost`` (rows, W, K), cell (s, x, j) for
        disparity ``lo[s, x] + j``."""
        raise NotImplementedError

    def blocks(self, rows: slice, lo: np.ndarray, hi: np.ndarray) -> list[RowBlock]:
        """Row blocks filled directly: each disparity's costs are a slice of each block's band
        (the reference), or every cell of a block at once by the compiled kernel."""
        self._strip(rows.start, rows.stop)
        n, w = lo.shape
        if self.compiled_blocks and compiled(self.kernels):
            lo_c, hi_c = np.ascontiguousarray(lo, np.int32), np.ascontiguousarray(hi, np.int32)
            # the masks in their own layout (a mirrored view's are reversed views): not copied
            valid = (np.asarray(self.left_valid, bool), np.asarray(self.right_valid, bool))
            done = []
            for r0, r1, off, k in block_spans(lo, hi):
                cells = np.empty((r1 - r0, k, w), np.float32)
                self._kernel_block(cells, rows.start, r0, off, lo_c, hi_c, valid)
                done.append(RowBlock(r0, r1, off, cells))
            return done
        out = [
            RowBlock(r0, r1, off, np.full((r1 - r0, k, w), INVALID, np.float32))
            for r0, r1, off, k in block_spans(lo, hi)
        ]

        def put(d: int, ra: int, rb: int, x0: int, x1: int, cost: np.ndarray, ok: np.ndarray) -> None:
            for b in out[ra // out[0].cost.shape[0] :]:
                if b.r0 >= rb:
                    break
                j = d - b.offset
                a, z = max(ra, b.r0), min(rb, b.r1)
                if a < z and 0 <= j < b.cost.shape[1]:
                    np.copyto(b.cost[a - b.r0 : z - b.r0, j, x0:x1], cost[a - ra : z - ra], where=ok[a - ra : z - ra])

        for c0 in range(0, w, self.block):
            c1 = min(w, c0 + self.block)
            self._fill_block(put, rows.start, c0, lo[:, c0:c1], hi[:, c0:c1])
        return out

    def _fill_block(self, put, r0: int, c0: int, lo: np.ndarray, hi: np.ndarray) -> None:
        """Costs of columns [c0, c0 + lo.shape[1]) of the strip starting at image row r0, one
        disparity at a time: ``put(d, ra, rb, x0, x1, cost, candidate)`` stores the costs of strip
        rows [ra, rb) and image columns [x0, x1)."""
        assert self.shape is not None, "prepare() first"
        w_img = self.shape[1]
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
            ya, yb = r0 + ra, r0 + rb  # image rows; the strip's arrays start at row r0
            la, lb = x0 - c0, x1 - c0  # block-local columns
            ok = need[ra:rb, la:lb] & self.left_valid[ya:yb, x0:x1] & self.right_valid[ya:yb, x0 - d : x1 - d]
            cost, ok = self._box(ra, rb, x0, x1, d, ok)
            put(d, ra, rb, x0, x1, cost, ok)
