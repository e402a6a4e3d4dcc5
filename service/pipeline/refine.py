"""What follows a level's winners: fills and filters, the similarity at the winner, and the last
fill of pixels nothing reached."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.ndimage import distance_transform_edt

from service.pipeline.config import MatchConfig
from service.pipeline.filters import median, weighted_median
from service.pipeline.validation import fill_invalid
from service.pipeline.volume import INVALID, INVALID_THRESHOLD, RowBlock


def finish(
    d: np.ndarray,
    occluded: np.ndarray,
    mismatched: np.ndarray,
    ok: np.ndarray,
    guide: np.ndarray,
    config: MatchConfig,
) -> np.ndarray:
    """Filled and filtered (guided weighted median, or plain median) disparity: NaN at nodata
    and at the valid pixels that nothing fills along their row (a row whose right image is all
    nodata), which ``fill_missing`` fills once the level is whole."""
    if config.fill_occlusions:
        mism = mismatched if config.fill_mismatches else np.zeros_like(mismatched)
        d = fill_invalid(d, occluded, mism, ok, config.kernels)
    if config.weighted_median:
        d = weighted_median(
            d, guide, config.wm_radius, config.wm_sigma_grey, config.wm_sigma_px, kernels=config.kernels
        )
    else:
        d = median(d, config.median_size)
    d[~ok] = np.nan
    return d


#: rows above and below a run of rows with missing pixels in which ``fill_missing`` looks for values
FILL_REACH = 64


def fill_missing(d: np.ndarray, ok: np.ndarray, prior: Callable[[slice], np.ndarray]) -> None:
    """Give the valid pixels still NaN (``finish``) the value of the nearest pixel that has one,
    looked for within ``FILL_REACH`` rows of their run of rows, else ``prior(rows)`` (their
    interval's middle); in place, on the whole level, so that strips do not change it."""
    missing_rows = np.flatnonzero((ok & np.isnan(d)).any(axis=1))
    if missing_rows.size == 0:
        return
    # runs of rows with missing pixels, each with its reach
    breaks = np.flatnonzero(np.diff(missing_rows) > 1)
    for a, b in zip(missing_rows[np.r_[0, breaks + 1]], missing_rows[np.r_[breaks, -1]] + 1, strict=True):
        rows = slice(max(0, int(a) - FILL_REACH), min(d.shape[0], int(b) + FILL_REACH))
        part, good = d[rows], ok[rows]
        missing = good & np.isnan(part)
        have = good & ~missing
        if have.any():
            iy, ix = distance_transform_edt(~have, return_distances=False, return_indices=True)
            part[missing] = part[iy[missing], ix[missing]]
        else:
            part[missing] = prior(rows)[missing]


def similarity_at(blocks: list[RowBlock], d: np.ndarray, cost) -> np.ndarray:
    """Similarity at the (rounded) disparity ``d`` where it is a candidate of the row blocks'
    costs, else 0."""
    raw = np.empty(d.shape, np.float32)
    for b in blocks:
        kb = b.cost.shape[1]
        k = np.rint(np.nan_to_num(d[b.r0 : b.r1], nan=-1e6)).astype(np.int64) - b.offset
        got = np.take_along_axis(b.cost, np.clip(k, 0, kb - 1)[:, None, :], axis=1)[:, 0]
        raw[b.r0 : b.r1] = np.where((k >= 0) & (k < kb), got, INVALID)
    usable = raw < INVALID_THRESHOLD
    return np.where(usable, cost.similarity(np.where(usable, raw, 1.0)), 0.0)
