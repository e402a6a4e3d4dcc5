"""One pyramid level: its two views (the right one mirrored), matched in row strips whose SGM
paths cross them exactly (the upward pass first), then checked left against right, filled and
filtered (``service.pipeline.refine``); a level gives a ``LevelResult``."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import numpy as np

from service.core import allocator
from service.pipeline import matching_cost
from service.pipeline.config import MatchConfig
from service.pipeline.disparity import winner_take_all_blocks
from service.pipeline.kernels import thread_share
from service.pipeline.refine import fill_missing, finish, similarity_at
from service.pipeline.seams import SpillStore, keep_blocks, kept_blocks
from service.pipeline.sgm import PathState, Penalties, VerticalScan, aggregate_blocks
from service.pipeline.sgm import paths as sgm_paths
from service.pipeline.strips import cache_disk_bytes, cost_cache, margin_rows, plan_strips
from service.pipeline.timings import Timings
from service.pipeline.validation import left_right_check
from service.pipeline.volume import ROW_BLOCK, RowBlock, block_spans

Progress = Callable[[float, str], None]

#: the narrowest NCC level whose two views run in two threads with the NumPy kernels: narrower,
#: NumPy's many short calls hand the GIL back and forth and two threads are slower than one
#: (``python -m benchmarks.view_threads``)
THREADED_VIEWS_MIN_WIDTH = 640


@dataclass
class LevelResult:
    """One level's maps (level pixels): the left view's disparity (float32, NaN at nodata),
    similarity, occlusion and mismatch (bool), the right view's disparity (None at the last
    level), the row strips it was matched in, and each view's raw winners at the pixels whose
    left-right check failed (NaN elsewhere; None at the last level or without
    ``MatchConfig.upper_from_raw``)."""

    disparity: np.ndarray
    similarity: np.ndarray
    occlusion: np.ndarray
    mismatch: np.ndarray
    disparity_right: np.ndarray | None
    strips: int
    flagged: np.ndarray | None
    flagged_right: np.ndarray | None


def cap_band(lo: np.ndarray, hi: np.ndarray, valid: np.ndarray, cap: int) -> int:
    """Narrow intervals wider than ``cap`` candidates to ``cap`` around their middle (in place);
    returns how many valid pixels were narrowed."""
    wide = valid & (hi - lo + 1 > cap)
    if wide.any():
        mid = (lo[wide].astype(np.int64) + hi[wide]) // 2
        lo[wide] = mid - (cap - 1) // 2
        hi[wide] = lo[wide] + cap - 1
    return int(wide.sum())


@dataclass
class View:
    """One view of a level as the matcher sees it (the right view mirrored)."""

    cost: matching_cost.MatchingCost
    guide: np.ndarray
    #: the other view's image in this view's frame (edge penalties read its grey steps)
    other: np.ndarray
    valid: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    penalties: Penalties
    #: similarity under which a matched pixel counts as occluded (0: left-right check only)
    occlusion_similarity: float = 0.0

    #: the widest interval of each image row (candidates, at least 1; set from lo and hi)
    row_band: np.ndarray = field(init=False)
    #: the band of each image row's row block (candidates: SGM's cells per pixel of the row)
    row_span: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        # nodata pixels get an empty interval, in place (the level's own interval arrays)
        self.lo[~self.valid] = 1
        self.hi[~self.valid] = 0
        self.row_band = np.maximum(1, (self.hi - self.lo + 1).max(axis=1))
        spans = block_spans(self.lo, self.hi)
        self.row_span = np.repeat([k for *_, k in spans], [r1 - r0 for r0, r1, *_ in spans])

    def prior(self, rows: slice) -> np.ndarray:
        """The middle of each pixel's interval over ``rows`` (pixels), float32."""
        return (0.5 * (self.lo[rows] + self.hi[rows])).astype(np.float32)


def directions(view: View, config: MatchConfig) -> tuple[tuple[int, int], ...]:
    """A view's SGM paths: its cost's own (``sgm_directions``: the fused cost's card), else the
    configuration's."""
    return sgm_paths(getattr(view.cost, "sgm_directions", None) or config.directions)


def cost_blocks(view: View, rows: slice, timings: Timings) -> list[RowBlock]:
    f0 = view.cost.feature_seconds
    with timings.stage("cost"):
        vol = view.cost.blocks(rows, view.lo[rows], view.hi[rows])
    features = view.cost.feature_seconds - f0  # learned costs: network inference, apart from similarity
    if features:
        timings["features"] += features
        timings["cost"] -= features
    return vol


def wta(
    view: View,
    rows: slice,
    config: MatchConfig,
    timings: Timings,
    enter: dict[int, PathState] | None = None,
    keep: dict[int, set[int]] | None = None,
    cached: SpillStore | None = None,
):
    """Cost volume, SGM and winner-take-all of one view over ``rows``; the vertical paths enter
    with ``enter`` and the states at ``keep`` are returned (``aggregate_blocks``). The cost
    blocks come from ``cached`` when it holds them all."""
    with timings.stage("cost"):
        vol = kept_blocks(cached, rows) if cached is not None else None
    if vol is None:
        vol = cost_blocks(view, rows, timings)
    other = view.other if view.penalties.edges else None
    kept: dict[tuple[int, int], PathState] = {}
    with timings.stage("sgm"):
        blocks = aggregate_blocks(
            vol,
            view.penalties,
            view.guide,
            directions(view, config),
            other,
            rows.start,
            enter,
            keep,
            kept,
            view.cost.kernels,
        )
    with timings.stage("disparity"):
        d, has = winner_take_all_blocks(blocks, view.lo[rows].shape, view.cost.kernels)
    return vol, d, has, kept


#: the share of a level cut into strips that its progress gives the upward pass, which computes
#: the costs the strips then read back (kept on disk), and within that pass the share of the
#: fused cost's planning scans: roughly their times on the 1024^2 aerial pair
UPWARD_SHARE, PLAN_SHARE = 0.6, 0.3


def upward_states(
    view: View,
    strips: list[tuple[int, int, int, int]],
    config: MatchConfig,
    timings: Timings,
    report: Progress | None = None,
) -> tuple[SpillStore, SpillStore]:
    """The upward paths' state at the row below each strip (``e1``), from one upward scan over
    the level's strip cores, bottom first, as far up as the highest such row: what each strip's
    upward paths enter with, so that strips give the sums of one pass over the level. Costs
    the upward paths twice below that row; the states take at most ``seams.SEAM_SHARE`` of the
    budget in memory (half for each view), the rest waits on disk. The cost blocks computed
    here are kept for the strips that read them (``strips.cost_cache``); those that do not fit are
    computed again there. The view's cost is told the rows it will be asked for first
    (``plan_rows``: the cores here, then the strips with their margins). ``report`` (fraction
    of this pass, stage) hears of its progress, the planning's and each strip's steps. Returns
    (the states, the cost blocks)."""
    want = {e1 for *_, e1 in strips if e1 < view.guide.shape[0]}
    other = view.other if view.penalties.edges else None
    budget = config.memory_budget_mb * 2**20 / 2
    cores = [slice(r0, r1) for r0, r1, _, _ in strips]
    requests = cores + [slice(e0, e1) for *_, e0, e1 in strips]
    if report is not None:
        report(0.0, "planning the strips")
        view.cost.on_step = lambda f, stage: report(PLAN_SHARE * f, f"planning the strips: {stage}")
    with timings.stage("cost"):
        view.cost.plan_rows(view.lo, view.hi, requests, cores, budget, cache_disk_bytes(config))
    states = SpillStore(budget)
    costs = cost_cache(config)
    reads = Counter(r for *_, e0, e1 in strips for r in range(e0, e1, ROW_BLOCK))
    upward = VerticalScan(view.penalties, view.guide, directions(view, config), -1, other, view.cost.kernels)
    highest = min(want, default=view.guide.shape[0])
    for done, (r0, r1, _, _) in enumerate(strips[::-1]):
        rows = slice(r0, r1)
        if report is not None:

            def step(f: float, stage: str, done: int = done, r0: int = r0, r1: int = r1) -> None:
                share = PLAN_SHARE + (1 - PLAN_SHARE) * (done + f) / len(strips)
                report(share, f"rows {r0}-{r1}: {stage}")

            view.cost.on_step = step
            step(0.0, "costs")
        blocks = cost_blocks(view, rows, timings)
        if r1 > highest:  # above the highest row whose state is read, the scan has no use
            with timings.stage("sgm"):
                for r, state in upward.advance(blocks, rows, want).items():
                    states.put(r, state)
        with timings.stage("cost"):
            keep_blocks(costs, blocks, r0, reads=reads.__getitem__)
    view.cost.on_step = None
    return states, costs


def match_level(
    views: tuple[View, View], config: MatchConfig, timings: Timings, progress: Progress, last: bool = False
) -> LevelResult:
    """One level matched in row strips (``LevelResult``). At the ``last`` (full-resolution)
    level nothing reads the right disparity after the left-right check, so it is neither
    filled, filtered nor kept, and nothing reads the raw winners (``intervals.propagate``'s
    ``flagged_raw``)."""
    left, right = views
    w = left.guide.shape[1]
    row_band = np.maximum(left.row_span, right.row_span)
    strips = plan_strips(
        row_band, w, config.memory_budget_mb, margin_rows(config), left.cost.bytes_per_pixel, left.cost.bytes_per_cell
    )
    threads = views_in_threads(left, config)
    t_left, t_right = Timings(), Timings()
    up = ((SpillStore(0), SpillStore(0)), (SpillStore(0), SpillStore(0)))
    strips_progress = progress
    if len(strips) > 1:  # SGM's paths cross the strips as one pass over the level would

        def up_step(f: float, stage: str) -> None:
            progress(UPWARD_SHARE * f, f"upward pass, {stage}")

        up = both(
            threads,
            partial(upward_states, left, strips, config, t_left, up_step),  # one view reports
            partial(upward_states, right, strips, config, t_right),
            config.kernels,
        )

        def strips_progress(f: float, stage: str) -> None:
            progress(UPWARD_SHARE + (1 - UPWARD_SHARE) * f, stage)

    try:
        return match_strips(views, strips, up, config, timings, t_left, t_right, strips_progress, last, threads)
    finally:
        for stores in up:
            for store in stores:
                store.close()
        for view in views:
            view.cost.end_rows()


def views_in_threads(view: View, config: MatchConfig) -> bool:
    """Whether a level's two views run in two threads (``MatchConfig.view_threads``): by default
    where a network's work (onnxruntime holds no GIL), the compiled kernels (one call per block,
    without the GIL) or long NumPy calls leave room for both."""
    if config.view_threads is not None:
        return config.view_threads
    if view.cost.kernels == "numba":
        return True
    return view.cost.name != "ncc" or view.guide.shape[1] >= THREADED_VIEWS_MIN_WIDTH


def both(
    threads: bool, first: Callable[[], Any], second: Callable[[], Any], kernels: str | None = None
) -> tuple[Any, Any]:
    """(first(), second()), in two threads (NumPy, onnxruntime and the kernels release the GIL)
    or in turn; in threads, each launches its parallel kernels on half the thread budget."""
    if not threads:
        return first(), second()

    def half(fn: Callable[[], Any]) -> Any:
        with thread_share(2, kernels):
            return fn()

    with ThreadPoolExecutor(2) as pool:
        job = pool.submit(half, second)
        return half(first), job.result()


def match_strips(
    views: tuple[View, View],
    strips: list[tuple[int, int, int, int]],
    up: tuple[tuple[SpillStore, SpillStore], tuple[SpillStore, SpillStore]],
    config: MatchConfig,
    timings: Timings,
    t_left: Timings,
    t_right: Timings,
    progress: Progress,
    last: bool,
    threads: bool = True,
):
    """``match_level``'s strips, top to bottom, each view's upward paths entering from ``up``
    (per view: the upward states and the cost blocks of ``upward_states``)."""
    left, right = views
    h, w = left.guide.shape
    disp = np.empty((h, w), np.float32)
    # the right view's map feeds the next level only
    disp_r = None if last else np.empty((h, w), np.float32)
    # the raw winners of the pixels whose check failed, for the next level's upper bounds
    hand_on = config.upper_from_raw and not last
    flagged = np.full((h, w), np.nan, np.float32) if hand_on else None
    flagged_r = np.full((h, w), np.nan, np.float32) if hand_on else None
    sim = np.zeros((h, w), np.float32)
    occ = np.zeros((h, w), bool)
    mism = np.zeros((h, w), bool)
    down: list[dict[int, PathState]] = [{}, {}]
    for i, (r0, r1, e0, e1) in enumerate(strips):
        ext = slice(e0, e1)
        core = slice(r0 - e0, r0 - e0 + (r1 - r0))
        # the downward paths enter the next strip with their state at the row before its first
        seam = strips[i + 1][2] - 1 if i + 1 < len(strips) else -1
        keep = {1: {seam}} if seam >= 0 else {}
        enter = [dict(down[side]) for side in (0, 1)]
        for side in (0, 1):
            state = up[side][0].pop(e1)
            if state is not None:
                enter[side][-1] = state

        def step(f: float, stage: str, r0: int = r0, r1: int = r1) -> None:
            progress((r0 + 0.9 * (r1 - r0) * f) / h, f"rows {r0}-{r1} of {h}: {stage}")

        left.cost.on_step = step  # one view reports: the other runs the same steps beside it
        (vol, d, has, kept_l), (vol_r, dm, has_m, kept_r) = both(
            threads,
            partial(wta, left, ext, config, t_left, enter[0], keep, up[0][1]),
            partial(wta, right, ext, config, t_right, enter[1], keep, up[1][1]),
            config.kernels,
        )
        down = [{1: kept[(1, seam)]} if (1, seam) in kept else {} for kept in (kept_l, kept_r)]
        for part in (t_left, t_right):
            timings.add(part)
        left.cost.on_step = None
        progress((r0 + 0.9 * (r1 - r0)) / h, f"rows {r0}-{r1} of {h}: both views matched")
        with timings.stage("validation"):
            dr, has_r = dm[:, ::-1], has_m[:, ::-1]
            ok, ok_r = left.valid[ext], right.valid[ext][:, ::-1]
            o, m = left_right_check(d, dr, config.lr_threshold, config.kernels)
            o |= ok & ~has
            o_r, m_r = left_right_check(dm, d[:, ::-1], config.lr_threshold, config.kernels)
            o_r = o_r[:, ::-1] | (ok_r & ~has_r)
            if left.occlusion_similarity > 0:  # learned levels: no convincing match is an occlusion too
                tau = left.occlusion_similarity
                o |= ok & has & ~m & (similarity_at(vol, d, left.cost) < tau)
                o_r |= ok_r & has_r & ~m_r[:, ::-1] & (similarity_at(vol_r, dm, right.cost) < tau)[:, ::-1]
            if flagged is not None and flagged_r is not None:
                flagged[r0:r1] = np.where((o | m)[core], d[core], np.nan)
                flagged_r[r0:r1] = np.where((o_r | m_r[:, ::-1])[core], dr[core], np.nan)
            d = finish(d, o, m, ok, left.guide[ext], config)
            if not last:
                dr = finish(dr, o_r, m_r[:, ::-1], ok_r, right.guide[ext][:, ::-1], config)
            s = similarity_at(vol, d, left.cost)
            disp[r0:r1] = d[core]
            if disp_r is not None:
                disp_r[r0:r1] = dr[core]
            sim[r0:r1] = np.clip(s[core], 0.0, 1.0)
            occ[r0:r1] = o[core] & ok[core]
            mism[r0:r1] = m[core] & ok[core]
        progress(r1 / h, f"rows {r0}-{r1} of {h}: checked and filled")
        allocator.release()
    with timings.stage("validation"):
        fill_missing(disp, left.valid, left.prior)
        if disp_r is not None:
            fill_missing(disp_r, right.valid[:, ::-1], lambda rows: right.prior(rows)[:, ::-1])
    return LevelResult(disp, sim, occ, mism, disp_r, len(strips), flagged, flagged_r)
