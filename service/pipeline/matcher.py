"""The multi-resolution matcher: coarse-to-fine over the pyramid, one banded volume per level.

Each level is processed in row strips with margins, so memory is bounded by the strip
(``memory_budget_mb``) and not the image. Disparity sign: left (x, y) <-> right (x - d, y).
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from service.errors import InputError
from service.pipeline import matching_cost, pyramid
from service.pipeline.disparity import right_disparity, winner_take_all
from service.pipeline.filters import median
from service.pipeline.intervals import propagate
from service.pipeline.sgm import DIRECTIONS_4, DIRECTIONS_8, Penalties, aggregate
from service.pipeline.validation import fill_occlusions, left_right_check
from service.pipeline.volume import INVALID_THRESHOLD

Progress = Callable[[float, str], None]


@dataclass
class MatchConfig:
    """Parameters of the matcher (disparities in pixels of the level they apply to)."""

    model: str = "ncc"
    window: int = 7
    penalties: Penalties = field(default_factory=lambda: Penalties(p1=0.05, p2=0.4))
    directions: int = 8
    levels: int | None = None
    max_coarse_range: int = 32
    min_coarse_size: int = 64
    dilate_disp: int = 7
    dilate_plane: int = 3
    lr_threshold: float = 1.0
    median_size: int = 3
    fill_occlusions: bool = True
    memory_budget_mb: float = 384.0
    strip_margin: int = 32

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class MatchResult:
    """Outputs at full resolution: disparity (float32, NaN = nodata), similarity (float32
    in [0, 1]), occlusion (uint8, 1 = occluded), mismatch (bool), and the run's metadata."""

    disparity: np.ndarray
    similarity: np.ndarray
    occlusion: np.ndarray
    mismatch: np.ndarray
    levels: list[pyramid.Level]
    timings: dict[str, float]


def check_range(width: int, disp_min: int, disp_max: int) -> None:
    """Refuse an inverted range or one that no pixel of an image ``width`` wide can use."""
    if disp_min > disp_max:
        raise InputError(f"inverted disparity range: disp_min {disp_min} > disp_max {disp_max}")
    if disp_max - disp_min >= width or disp_min <= -width or disp_max >= width:
        raise InputError(
            f"disparity range [{disp_min}, {disp_max}] is wider than the image ({width} px): "
            "no right pixel could match most of it"
        )


def default_range(width: int) -> tuple[int, int]:
    """The range used when none is given: [-width/8, width/8] rounded, at least [-1, 1]."""
    r = max(1, width // 8)
    return -r, r


def match(
    left: np.ndarray,
    right: np.ndarray,
    disp_min: int,
    disp_max: int,
    left_valid: np.ndarray | None = None,
    right_valid: np.ndarray | None = None,
    config: MatchConfig | None = None,
    progress: Progress | None = None,
) -> MatchResult:
    """Match an epipolar pair of float32 grey images (about 0..1) of the same shape."""
    config = config or MatchConfig()
    if left.shape != right.shape:
        raise InputError(f"left {left.shape[1]}x{left.shape[0]} and right {right.shape[1]}x{right.shape[0]} differ in size")
    shape = left.shape
    check_range(shape[1], disp_min, disp_max)
    lv = np.ones(shape, bool) if left_valid is None else left_valid.astype(bool)
    rv = np.ones(shape, bool) if right_valid is None else right_valid.astype(bool)
    if not lv.any():
        raise InputError("the left image has no valid pixel (all nodata)")
    if not rv.any():
        raise InputError("the right image has no valid pixel (all nodata)")
    plan = pyramid.plan_levels(
        shape, disp_min, disp_max, config.model, config.levels, config.max_coarse_range, config.min_coarse_size
    )
    for lvl in plan:
        if lvl.matcher not in matching_cost.available():
            raise InputError(f"unknown matcher {lvl.matcher!r}; available: {', '.join(matching_cost.available())}")
    timings: dict[str, float] = defaultdict(float)
    t0 = time.perf_counter()
    top = plan[0].index
    pyr_l = pyramid.build(left, lv, top)
    pyr_r = pyramid.build(right, rv, top)
    timings["pyramid"] += time.perf_counter() - t0
    # Work is roughly proportional to pixels x band: coarse levels weigh little.
    weights = np.array([lvl.shape[0] * lvl.shape[1] for lvl in plan], float)
    weights /= weights.sum()
    done = 0.0
    disp = None
    out = None
    for i, lvl in enumerate(plan):
        img_l, ok_l = pyr_l[lvl.index]
        img_r, ok_r = pyr_r[lvl.index]
        if disp is None:
            lo = np.full(lvl.shape, lvl.disp_min, np.int32)
            hi = np.full(lvl.shape, lvl.disp_max, np.int32)
        else:
            t = time.perf_counter()
            lo, hi = propagate(disp, lvl.shape, lvl.disp_min, lvl.disp_max, config.dilate_disp, config.dilate_plane)
            timings["intervals"] += time.perf_counter() - t
        cost = matching_cost.create(lvl.matcher, window=config.window)
        cost.prepare(img_l, img_r, ok_l, ok_r)

        def level_progress(f: float, stage: str, _i=i, _done=done) -> None:
            if progress:
                progress(_done + weights[_i] * f, f"level {lvl.index} {stage}")

        out = _match_level(cost, img_l, ok_l, lo, hi, config, timings, level_progress)
        done += weights[i]
        disp = out[0]
    assert out is not None
    disp, sim, occ, mism = out
    if progress:
        progress(1.0, "done")
    return MatchResult(disp, sim, occ.astype(np.uint8), mism, plan, dict(timings))


def _strip_rows(width: int, band: int, budget_mb: float) -> int:
    # cost + aggregate + the NCC scatter buffer, float32 each, plus per-pixel work arrays
    per_row = width * (band * 4 * 3 + 64)
    return max(16, int(budget_mb * 2**20 // per_row))


def _match_level(
    cost: matching_cost.MatchingCost,
    guide: np.ndarray,
    valid: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    config: MatchConfig,
    timings: dict[str, float],
    progress: Progress,
):
    """Disparity, similarity, occlusion and mismatch of one level, computed in row strips."""
    h, w = guide.shape
    lo = np.where(valid, lo, 1).astype(np.int32)
    hi = np.where(valid, hi, 0).astype(np.int32)
    band = int(max(1, (hi - lo + 1).max()))
    rows = _strip_rows(w, band, config.memory_budget_mb)
    margin = config.strip_margin if rows < h else 0
    directions = DIRECTIONS_8 if config.directions == 8 else DIRECTIONS_4
    disp = np.empty((h, w), np.float32)
    sim = np.zeros((h, w), np.float32)
    occ = np.zeros((h, w), bool)
    mism = np.zeros((h, w), bool)
    for r0 in range(0, h, rows):
        r1 = min(h, r0 + rows)
        e0, e1 = max(0, r0 - margin), min(h, r1 + margin)
        core = slice(r0 - e0, r0 - e0 + (r1 - r0))
        t = time.perf_counter()
        vol = cost.volume(slice(e0, e1), lo[e0:e1], hi[e0:e1])
        timings["cost"] += time.perf_counter() - t
        progress((r0 + 0.4 * (r1 - r0)) / h, "cost")
        t = time.perf_counter()
        agg = aggregate(vol, config.penalties, guide[e0:e1], directions)
        timings["sgm"] += time.perf_counter() - t
        progress((r0 + 0.9 * (r1 - r0)) / h, "sgm")
        t = time.perf_counter()
        d, idx, has = winner_take_all(agg, vol.offset)
        d_right = right_disparity(agg, vol.offset)
        del agg
        timings["disparity"] += time.perf_counter() - t
        t = time.perf_counter()
        ok = valid[e0:e1]
        o, m = left_right_check(d, d_right, config.lr_threshold)
        o |= ok & ~has
        if config.fill_occlusions:
            d = fill_occlusions(d, o | ~has, ok)
        d = median(d, config.median_size)
        d[~ok] = np.nan
        # similarity at the final (rounded) disparity where it lies in the band
        k = np.rint(np.nan_to_num(d, nan=-1e6)).astype(np.int64) - vol.offset
        inband = (k >= 0) & (k < vol.band)
        raw = np.take_along_axis(vol.cost, np.clip(k, 0, vol.band - 1)[:, :, None], axis=2)[:, :, 0]
        usable = inband & (raw < INVALID_THRESHOLD)
        s = np.where(usable, cost.similarity(np.where(usable, raw, 1.0)), 0.0)
        disp[r0:r1] = d[core]
        sim[r0:r1] = np.clip(s[core], 0.0, 1.0)
        occ[r0:r1] = o[core] & ok[core]
        mism[r0:r1] = m[core] & ok[core]
        timings["validation"] += time.perf_counter() - t
        progress(r1 / h, "level")
    return disp, sim, occ, mism
