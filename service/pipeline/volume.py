"""Banded cost volumes.

A banded volume stores, for each pixel (y, x), the costs of the disparities
``offset[y, x] + k`` for ``k`` in ``0 .. K-1``: an array ``cost`` of shape (H, W, K),
float32, and ``offset`` of shape (H, W), int32. Disparity sign: left (x, y) matches
right (x - d, y). A dense volume over a global range [dmin, dmax] is the special case
``offset == dmin`` everywhere and ``K == dmax - dmin + 1``.

Cells that are not candidates (outside the pixel's interval, outside the right image,
nodata) hold ``INVALID``, a large finite value: SGM treats it as +infinity without
the inf - inf pitfalls, and winner-take-all never picks it while a valid cell exists.

A row block (``RowBlock``) is the form SGM works on: ``ROW_BLOCK`` rows on one band for all
their pixels (from the smallest of their intervals' starts to the largest end), laid out
(rows, K_b, W), disparity-major. Block by block the band follows the intervals, so that a wide
interval costs its own block only, and every path is dense inside a block.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.pipeline.kernels import INVALID, INVALID_THRESHOLD, compiled

#: rows per row block
ROW_BLOCK = 16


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
        lo, band = banded_layout(lo, hi)
        return cls(np.full((*lo.shape, band), INVALID, np.float32), lo)

    @classmethod
    def from_blocks(
        cls, blocks: list[RowBlock], lo: np.ndarray, hi: np.ndarray, kernels: str | None = None
    ) -> BandedVolume:
        """Row blocks' costs on the banded layout of the intervals [lo, hi] (``from_intervals``'s)."""
        lo, band = banded_layout(lo, hi)
        return cls(blocks_cells([(b.r0, b.r1, b.offset, b.cost) for b in blocks], lo, band, kernels), lo)


def banded_layout(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, int]:
    """The offsets (int32, (H, W)) and band (candidates) of the banded volume of the intervals
    [lo, hi] (inclusive, pixels)."""
    lo = lo.astype(np.int32)
    width = hi.astype(np.int32) - lo + 1
    return lo, int(max(1, width.max(initial=1)))


@dataclass
class RowBlock:
    """Costs of image rows [r0, r1) on one band: ``cost`` (rows, K_b, W) float32, cell (y, j, x)
    for disparity ``offset + j`` (pixels); INVALID where no candidate is."""

    r0: int
    r1: int
    offset: int
    cost: np.ndarray


def block_spans(lo: np.ndarray, hi: np.ndarray, rows: int = ROW_BLOCK) -> list[tuple[int, int, int, int]]:
    """Row blocks (r0, r1, offset, band) covering the intervals [lo, hi] (inclusive, pixels) of
    their rows; a block without any interval gets a band of one cell."""
    n = lo.shape[0]
    spans = []
    for r0 in range(0, n, rows):
        r1 = min(n, r0 + rows)
        have = hi[r0:r1] >= lo[r0:r1]
        if have.any():
            off = int(lo[r0:r1][have].min())
            spans.append((r0, r1, off, int(hi[r0:r1][have].max()) - off + 1))
        else:
            spans.append((r0, r1, 0, 1))
    return spans


def to_blocks(volume: BandedVolume, rows: int = ROW_BLOCK, kernels: str | None = None) -> list[RowBlock]:
    """A banded volume as row blocks, each on the span of its pixels' candidate cells.
    ``kernels``: numpy (here, the reference) or numba (``kernels.volume``: the same blocks)."""
    if compiled(kernels):
        from service.pipeline.kernels import volume as kernel

        return [RowBlock(*part) for part in kernel.to_blocks(volume.cost, volume.offset, rows)]
    n = volume.shape[0]
    return [_to_block(volume.cost, volume.offset, r0, min(n, r0 + rows)) for r0 in range(0, n, rows)]


def _to_block(cost: np.ndarray, offset: np.ndarray, r0: int, r1: int) -> RowBlock:
    c = cost[r0:r1]
    off = offset[r0:r1].astype(np.int64)
    k = c.shape[2]
    valid = c < INVALID_THRESHOLD
    has = np.asarray(valid.any(axis=2))
    if not has.any():
        return RowBlock(r0, r1, 0, np.full((r1 - r0, 1, c.shape[1]), INVALID, np.float32))
    first = np.argmax(valid, axis=2)
    last = k - np.argmax(valid[:, :, ::-1], axis=2)
    lo = int((off + first)[has].min())
    kb = int((off + last)[has].max()) - lo
    # cell m of the block is cell m - shift of the pixel's own band (a shift below 0 where a
    # pixel's first cells are no candidates)
    dense = np.full((r1 - r0, kb, c.shape[1]), INVALID, np.float32)
    copy_shifted(dense, c.transpose(0, 2, 1), off - lo, has)
    return RowBlock(r0, r1, lo, dense)


#: cells per gather of ``blocks_cells`` (its index, mask and values: 13 bytes a cell)
GATHER_CELLS = 1 << 17


def blocks_cells(
    parts: list[tuple[int, int, int, np.ndarray]], offset: np.ndarray, band: int, kernels: str | None = None
) -> np.ndarray:
    """Row blocks' cells back on a banded volume's layout: (H, W, ``band``) float32 for the
    disparities ``offset[y, x] + k``, from parts (r0, r1, block offset, (rows, K_b, W) cells);
    INVALID where a cell lies outside its block's band. Gathers of a few rows, at most
    ``GATHER_CELLS`` cells each (a masked copy per distinct shift read the block once per shift).
    ``kernels``: numpy (this, the reference) or numba (``kernels.volume``: the same cells)."""
    if compiled(kernels):
        from service.pipeline.kernels import volume as kernel

        return kernel.blocks_cells(parts, offset, band)
    total = np.empty((*offset.shape, band), np.float32)
    w = offset.shape[1]
    k = np.arange(band, dtype=np.int64)
    step = max(1, GATHER_CELLS // max(1, w * band))
    covered = np.zeros(offset.shape[0], bool)
    for r0, r1, off, cells in parts:
        kb = cells.shape[1]
        covered[r0:r1] = True
        for a in range(r0, r1, step):
            b = min(r1, a + step)
            # cell k of a pixel's band is cell k + (offset - the block's offset) of the block
            index = (offset[a:b].astype(np.int64) - off)[:, :, None] + k
            outside = (index < 0) | (index >= kb)
            np.clip(index, 0, kb - 1, out=index)
            got = np.take_along_axis(cells[a - r0 : b - r0].transpose(0, 2, 1), index, axis=2)
            got[outside] = INVALID
            total[a:b] = got
    total[~covered] = INVALID
    return total


def copy_shifted(dst: np.ndarray, src: np.ndarray, shift: np.ndarray, where: np.ndarray | None = None) -> None:
    """dst[y, m, x] = src[y, m - shift[y, x], x] where that index lies in ``src`` (and ``where``),
    for (rows, K, W) arrays of other bands: one masked copy per distinct shift (few per block)."""
    kd, ks = dst.shape[1], src.shape[1]
    for sv in np.unique(shift if where is None else shift[where]).tolist():
        m0, m1 = max(0, sv), min(kd, sv + ks)
        if m0 < m1:
            mask = shift == sv if where is None else where & (shift == sv)
            np.copyto(dst[:, m0:m1], src[:, m0 - sv : m1 - sv], where=mask[:, None, :])
