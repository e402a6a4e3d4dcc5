"""The fusion classifier's inputs per candidate cell: the one definition, which the matcher's
fused cost and the classifier's training (``training.fusion``) both call."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import distance_transform_edt, maximum_filter, minimum_filter

from service.pipeline.kernels import compiled
from service.pipeline.noise import grey_deviation
from service.pipeline.volume import INVALID_THRESHOLD

#: grey step (images in 0..1) over which a pixel is on a strong edge
EDGE_THRESHOLD = 0.08
EDGE_DISTANCE_CLIP = 16.0
#: per-pixel context channels (gradient, 5 x 5 deviation, edge distance)
CONTEXT_CHANNELS = 3
#: default window (px, odd; ``FusionSpec.range_window``) and scale (px) of the winner-range inputs
RANGE_WINDOW = 9
RANGE_SCALE = 8.0
#: scale (px) of the cross-check input, d minus the right view's cosine winner at x - d, clipped
#: to [-2, 2] in these units (2 where the right pixel is outside the image or has no candidate)
CROSS_SCALE = 4.0


def input_count(costs: int, cross_check: bool = False, noise_input: bool = False) -> int:
    """Classifier inputs per cell for ``costs`` base costs (and the cross-check and noise inputs)."""
    return 3 * costs + CONTEXT_CHANNELS + int(noise_input) + 3 + int(cross_check)


def context_features(image: np.ndarray, noise: float | None = None) -> np.ndarray:
    """(H, W, 3) float32 per-pixel context of a grey image in about 0..1: gradient magnitude,
    5 x 5 standard deviation, distance to the nearest strong edge / ``EDGE_DISTANCE_CLIP``; with
    ``noise`` (the pair's, ``pair_noise``) a fourth channel, min(noise / std, 1): the share of
    the local grey variation that noise alone would give (near 1 on a flat noisy wall: the estimate keeps
    the flattest blocks, so it reads a flat image's noise about a quarter low)."""
    img = image.astype(np.float32, copy=False)
    gx = np.zeros_like(img)
    gy = np.zeros_like(img)
    gx[:, 1:-1] = 0.5 * (img[:, 2:] - img[:, :-2])
    gy[1:-1] = 0.5 * (img[2:] - img[:-2])
    grad = np.hypot(gx, gy)
    std = grey_deviation(img)
    edges = grad > EDGE_THRESHOLD / 2  # central difference: half the step
    if edges.any():
        dist = distance_transform_edt(~edges).astype(np.float32)
    else:
        dist = np.full(img.shape, EDGE_DISTANCE_CLIP, np.float32)
    dist = np.minimum(dist, EDGE_DISTANCE_CLIP) / np.float32(EDGE_DISTANCE_CLIP)
    channels = [grad, std, dist]
    if noise is not None:
        channels.append(np.minimum(np.float32(noise) / np.maximum(std, np.float32(1e-6)), 1.0))
    return np.stack(channels, axis=2).astype(np.float32)


def _best_and_margin(masked: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per pixel of a volume (n, W, K) with +inf at non-candidates: the best cost (0 where none),
    its band index and the margin to the best cell at least two disparities from it (1 where
    there is none). Overwrites ``masked`` (the caller's temporary)."""
    k = masked.shape[2]
    kbest = np.argmin(masked, axis=2)[:, :, None]
    best = np.take_along_axis(masked, kbest, axis=2)[:, :, 0]
    # the best beyond the winner's +-1: blank the three cells around it (clipped at the band's
    # ends, where that blanks the winner again) and take the minimum
    for dk in (-1, 0, 1):
        np.put_along_axis(masked, np.clip(kbest + dk, 0, k - 1), np.float32(np.inf), axis=2)
    second = masked.min(axis=2)
    with np.errstate(invalid="ignore"):
        margin = np.where(np.isfinite(second) & np.isfinite(best), second - best, 1.0).astype(np.float32)
    best = np.where(np.isfinite(best), best, 0.0).astype(np.float32)
    return best, kbest[:, :, 0], margin


@dataclass
class PixelStats:
    """What ``fusion_inputs`` reads per pixel of volumes (n, W, K): the candidate cells (every
    cost has them), each cost's best and margin, and the lowest and highest cosine winner around
    (over the spec's ``range_window``), +inf and -inf where no pixel nearby has candidates."""

    valid: np.ndarray
    best: list[np.ndarray]
    margin: list[np.ndarray]
    wmin: np.ndarray
    wmax: np.ndarray


def pixel_stats(
    costs: list[np.ndarray],
    offset: np.ndarray,
    window: int = RANGE_WINDOW,
    kernels: str | None = None,
    hi: np.ndarray | None = None,
) -> PixelStats:
    """``PixelStats`` of base cost volumes (n, W, K) sharing ``offset`` (n, W), the cosine last
    (without it, the last aggregated NCC); the winner range of the last cost over ``window`` x
    ``window`` pixels. ``kernels``: numpy (here, the reference) or numba (``kernels.fused``: the
    same statistics, each pixel's cells read only up to its interval's end ``hi`` when given:
    beyond it no cost may have a candidate)."""
    best, margin = [], []
    if compiled(kernels):
        from service.pipeline.kernels import fused as kernel

        k = costs[0].shape[2]
        top = np.full(offset.shape, k, np.int64) if hi is None else hi.astype(np.int64) - offset + 1
        width = np.ascontiguousarray(np.clip(top, 0, k), np.int32)
        valid = kernel.pixel_candidates(costs, width)
        for c in costs:
            b, kbest, m = kernel.best_margins(c, valid, width)
            best.append(b)
            margin.append(m)
    else:
        valid = np.ones(costs[0].shape, bool)
        for c in costs:
            valid &= c < INVALID_THRESHOLD
        for c in costs:
            b, kbest, m = _best_and_margin(np.where(valid, c, np.float32(np.inf)))
            best.append(b)
            margin.append(m)
    # the last cost's (the cosine's) winners; a pixel without candidates has none and takes no
    # part (its own inputs do not exist, and every candidate's window holds its own pixel)
    winner = (offset + kbest).astype(np.float32)
    has = valid.any(axis=2)
    wmin = minimum_filter(np.where(has, winner, np.float32(np.inf)), window, mode="nearest")
    wmax = maximum_filter(np.where(has, winner, np.float32(-np.inf)), window, mode="nearest")
    return PixelStats(valid, best, margin, wmin, wmax)


def cell_inputs(
    costs: list[np.ndarray],
    stats: PixelStats,
    context: np.ndarray,
    offset: np.ndarray,
    right_edge: np.ndarray,
    rows: slice,
    prune_costs: tuple[int, ...] = (),
    prune: float = np.inf,
    right_winner: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``fusion_inputs`` of the volumes' rows ``rows`` only, from their ``pixel_stats``."""
    costs = [c[rows] for c in costs]
    n, w, k = costs[0].shape
    valid = stats.valid[rows]
    best = [b[rows] for b in stats.best]
    kept = valid
    if prune_costs:
        hopeless = np.ones((n, w, k), bool)
        for j in prune_costs:
            hopeless &= (costs[j] - best[j][:, :, None]) > prune
        kept = valid & ~hopeless
    cell = np.flatnonzero(kept)  # C-order cell indices
    pix = cell // k
    band = (cell - pix * k).astype(np.int32)
    channels = context.shape[2]
    noise_input = channels > CONTEXT_CHANNELS
    out = np.empty((input_count(len(costs), right_winner is not None, noise_input), cell.size), np.float32)
    for j, (c, b, m) in enumerate(zip(costs, best, stats.margin, strict=True)):
        np.take(c, cell, out=out[3 * j])
        np.subtract(out[3 * j], np.take(b, pix), out=out[3 * j + 1])
        np.take(m[rows], pix, out=out[3 * j + 2])
    j = 3 * len(costs)
    for ch in range(channels):
        np.take(context[rows, :, ch], pix, out=out[j + ch])
    j += channels
    d = np.take(offset[rows], pix) + band
    np.clip((d - np.take(stats.wmin[rows], pix)) / RANGE_SCALE, -2.0, 2.0, out=out[j])
    np.clip((np.take(stats.wmax[rows], pix) - d) / RANGE_SCALE, -2.0, 2.0, out=out[j + 1])
    y = pix // w
    right_col = pix - y * w - d
    cols = np.clip(right_col, 0, w - 1)
    np.take(right_edge[rows], y * w + cols, out=out[j + 2])
    if right_winner is not None:
        seen = np.take(right_winner[rows], y * w + cols)
        with np.errstate(invalid="ignore"):
            gap = np.clip((d - seen) / np.float32(CROSS_SCALE), -2.0, 2.0)
        out[j + 3] = np.where((right_col >= 0) & (right_col < w) & np.isfinite(seen), gap, 2.0)
    return out, valid, kept


def fusion_inputs(
    costs: list[np.ndarray],
    context: np.ndarray,
    offset: np.ndarray,
    right_edge: np.ndarray,
    prune_costs: tuple[int, ...] = (),
    prune: float = np.inf,
    right_winner: np.ndarray | None = None,
    range_window: int = RANGE_WINDOW,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Classifier inputs of the candidate cells of banded volumes sharing one offset.

    ``costs``: base cost volumes (n, W, K) float32 (``INVALID`` at non-candidates), the learned
    cosine last; ``context``: (n, W, 3 or 4) from ``context_features`` of the left image; ``offset``:
    (n, W) disparity of band index 0; ``right_edge``: (n, W) the right image's edge-distance
    channel. A cell is a candidate when every cost has it. A candidate whose cost exceeds its
    pixel's best by more than ``prune`` in every cost of ``prune_costs`` is pruned: hopeless for
    every expert, it gets no inputs (the matcher gives it the largest cost). Returns (inputs
    (F, N) float32, one input per row, one kept cell per column in C order; candidate mask and
    kept mask, (n, W, K) each).

    Besides each cost's cell value, cell minus best and margin and the left context, a cell has:
    its disparity's place between the lowest and highest winner of the last cost (the cosine)
    among the pixels with candidates over ``range_window`` x ``range_window`` pixels, in units
    of ``RANGE_SCALE`` px and clipped to [-2, 2] (near a depth jump both surfaces' disparities
    are there, and a wide receptive field prefers the nearer one), and the right image's edge
    distance at x - d. With ``right_winner`` ((n, W), the right view's own cosine winner at each
    right pixel, NaN where none: ``LearnedCost.right_winners``), one more input, the left-right
    cross-check of the cell: d minus the right winner at x - d, in units of ``CROSS_SCALE`` px,
    clipped to [-2, 2] (2 where x - d is outside the image or has no winner). A background pixel
    that takes the foreground's disparity lands on a right pixel whose own winner is the
    background's (the left-right difference of CBMV's confidence inputs). (``pixel_stats`` then
    ``cell_inputs``: a strip computes the first once and the second block by block.)
    """
    stats = pixel_stats(costs, offset, range_window)
    rows = slice(0, costs[0].shape[0])
    return cell_inputs(costs, stats, context, offset, right_edge, rows, prune_costs, prune, right_winner)
