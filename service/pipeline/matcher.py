"""The multi-resolution matcher: coarse-to-fine over the pyramid, one banded volume per level.

Each level is processed in row strips with margins, so the cost volumes and SGM's work arrays
are bounded by ``memory_budget_mb``; the level's images, intervals, learned features and output
maps are held whole and grow with the image. Strips do not change results: SGM's vertical paths
cross them with their state (``level.upward_states``, ``aggregate_blocks``' ``enter``), a cost that
reads rows beyond a strip is told the strips ahead (``MatchingCost.plan_rows``), and what
follows SGM reads rows within the margins only. Disparity sign: left (x, y) <-> right (x - d, y).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

from service.core.request import FieldError
from service.pipeline import matching_cost, pyramid
from service.pipeline.config import ConfigError, MatchConfig
from service.pipeline.intervals import interval_dtype, propagate
from service.pipeline.kernels import KernelsError, resolve
from service.pipeline.level import LevelResult, Progress, View, cap_band, match_level
from service.pipeline.noise import noise_ratio, noise_scale
from service.pipeline.penalties import level_penalties, occlusion_similarity
from service.pipeline.timings import Timings

__all__ = ["MatchConfig", "MatchResult", "Progress", "learned_level_set", "level_plan", "match"]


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
    #: the kernels that ran (numpy or numba)
    kernels: str = "numpy"


def match(
    left: np.ndarray,
    right: np.ndarray,
    disp_min: int,
    disp_max: int,
    left_valid: np.ndarray | None = None,
    right_valid: np.ndarray | None = None,
    config: MatchConfig | None = None,
    progress: Progress | None = None,
    trace: list[dict] | None = None,
    levels: list[pyramid.Level] | None = None,
) -> MatchResult:
    """Match an epipolar pair of float32 grey images (about 0..1) of the same shape, over the
    range [disp_min, disp_max] that ``service.plan`` has checked.

    ``levels``: the plan's pyramid levels (``MatchPlan.pyramid_levels``; default: planned
    here by ``level_plan``). ``trace``, when given, receives one dict per level (index, lo, hi,
    valid, disparity) for inspection and tests.
    """
    config = config or MatchConfig()
    try:
        kernels = resolve(config.kernels)
    except KernelsError as e:
        raise ConfigError([FieldError("kernels", str(e))]) from None
    shape = left.shape
    # the request was checked by the plan step (service.plan) and the pair by its data step
    assert right.shape == shape, (shape, right.shape)
    lv = np.ones(shape, bool) if left_valid is None else np.asarray(left_valid, bool)
    rv = np.ones(shape, bool) if right_valid is None else np.asarray(right_valid, bool)
    assert lv.any() and rv.any(), "a view without a valid pixel"
    if levels is None:
        plan = level_plan(config, shape, disp_min, disp_max)
    else:
        plan = list(levels)
        assert (plan[-1].index, plan[-1].shape) == (0, shape), (plan[-1], shape)
    assert abs(disp_min) < shape[1] and abs(disp_max) < shape[1] and disp_min <= disp_max, (disp_min, disp_max)
    timings = Timings()
    top = plan[0].index
    with timings.stage("pyramid"):
        pyr: list[list | None] = [pyramid.build(left, lv, top), pyramid.build(right, rv, top)]
    # the pyramid holds what the levels need: the caller's images go when the caller lets them
    del left, right
    # Work is roughly proportional to pixels x band: coarse levels weigh little.
    weights = np.array([lvl.shape[0] * lvl.shape[1] for lvl in plan], float)
    weights /= weights.sum()
    done = 0.0
    disp = disp_r = raw = raw_r = None
    out: LevelResult | None = None
    for i, lvl in enumerate(plan):
        (img_l, ok_l), (img_r, ok_r) = (p[lvl.index] for p in pyr)  # type: ignore[index]
        for p in pyr:  # each level is read once: the level's own locals hold it from here
            p[lvl.index] = None  # type: ignore[index]
        if disp is None:
            dtype = interval_dtype(lvl.disp_min, lvl.disp_max)
            lo = np.full(lvl.shape, lvl.disp_min, dtype)
            hi = np.full(lvl.shape, lvl.disp_max, dtype)
            lo_r, hi_r = lo.copy(), hi.copy()
        else:
            args = (
                lvl.shape,
                lvl.disp_min,
                lvl.disp_max,
                config.dilate_disp,
                config.dilate_plane,
                config.dilate_plane_up,
            )
            assert disp_r is not None  # set with disp by the level above
            with timings.stage("intervals"):
                lo, hi = propagate(disp, *args, flagged_raw=raw)
                lo_r, hi_r = propagate(disp_r, *args, flagged_raw=raw_r)
            disp = disp_r = raw = raw_r = out = None  # the coarser level's maps, read for the last time
        # The right view is matched as a left view in mirrored images: mirrored right (x', y)
        # matches mirrored left (x' - d, y) with the same d, so one code path serves both.
        capped = cap_band(lo, hi, ok_l, config.max_band) + cap_band(lo_r, hi_r, ok_r, config.max_band)
        window = config.ncc_window(lvl.index)
        cost = matching_cost.create(
            lvl.matcher, window, config.similarity, config.threads, config.precision, config.mlp_split
        )
        cost.kernels = kernels
        cost.prepare(img_l, img_r, ok_l, ok_r)
        cost_r = cost.mirror()
        cost_r.kernels = kernels
        cost_r.prepare(img_r[:, ::-1], img_l[:, ::-1], ok_r[:, ::-1], ok_l[:, ::-1])

        def level_progress(f: float, stage: str, _i=i, _done=done, _index=lvl.index) -> None:
            if progress:
                progress(_done + weights[_i] * f, f"level {_index}: {stage}")

        noise_factor = 1.0
        if lvl.matcher == "ncc" and lvl.index == 0 and config.ncc_noise_adaptive:
            noise_factor = noise_scale(noise_ratio(img_l, img_r, ok_l, ok_r), config.ncc_noise_adaptive)
        pen = level_penalties(config, lvl.matcher, cost, noise_factor)
        tau = 0.0 if lvl.matcher == "ncc" else occlusion_similarity(config, cost)
        views = (
            View(cost, img_l, img_r, ok_l, lo, hi, pen, tau),
            View(cost_r, img_r[:, ::-1], img_l[:, ::-1], ok_r[:, ::-1], lo_r[:, ::-1], hi_r[:, ::-1], pen, tau),
        )
        widest = int(max(views[0].row_band.max(), views[1].row_band.max()))
        out = match_level(views, config, timings, level_progress, last=i == len(plan) - 1)
        plan[i] = lvl = replace(
            lvl,
            penalties=asdict(pen),
            widest_band=widest,
            capped_pixels=capped,
            strips=out.strips,
            aggregation_scale=getattr(cost, "aggregation_scale", None),
        )
        done += weights[i]
        disp, disp_r = out.disparity, out.disparity_right
        raw, raw_r = out.flagged, out.flagged_right  # the raw winners where the check failed (None at level 0, or off)
        if trace is not None:
            trace.append({"index": lvl.index, "lo": lo, "hi": hi, "valid": ok_l, "disparity": disp})
        # nothing of this level but its maps is needed by the next one
        del views, cost, cost_r, img_l, img_r, ok_l, ok_r, lo, hi, lo_r, hi_r
    assert out is not None
    disp, sim, occ, mism = out.disparity, out.similarity, out.occlusion, out.mismatch
    if progress:
        progress(1.0, "done")
    return MatchResult(disp, sim, occ.view(np.uint8), mism, plan, dict(timings), kernels)


def level_plan(config: MatchConfig, shape: tuple[int, int], disp_min: int, disp_max: int) -> list[pyramid.Level]:
    """The pyramid levels of a match (coarsest first), each with its matcher: the model at the
    learned levels, NCC elsewhere. Learned levels the configuration names (not the paper's
    split, which applies to whatever levels there are) must be levels of the plan
    (learned-level-outside). What ``match`` runs and ``memory.estimate`` counts."""
    learned = learned_level_set(config)
    matchers = {k: ("ncc" if config.model == "ncc" or k not in learned else config.model) for k in range(32)}
    return pyramid.plan_levels(
        shape,
        disp_min,
        disp_max,
        matchers,
        config.levels,
        config.max_coarse_range,
        config.min_coarse_size,
        config.learned_levels if config.model != "ncc" else None,
    )


def learned_level_set(config: MatchConfig) -> set[int]:
    """The levels that use the learned model: the configured ones, else the paper's split (NCC
    at 1/8 and coarser, the model from 1/4 to full resolution)."""
    if config.learned_levels is not None:
        return set(config.learned_levels)
    return set(range(config.fine_from + 1))
