"""The multi-resolution matcher: coarse-to-fine over the pyramid, one banded volume per level.

Each level is processed in row strips with margins, so the cost volumes and SGM's work arrays
are bounded by ``memory_budget_mb``; the level's images, intervals, learned features and output
maps are held whole and grow with the image. Strips do not change results: SGM's vertical paths
cross them with their state (``_upward_states``, ``aggregate_blocks``' ``enter``), a cost that
reads rows beyond a strip is told the strips ahead (``MatchingCost.plan_rows``), and what
follows SGM reads rows within the margins only. Disparity sign: left (x, y) <-> right (x - d, y).
"""

from __future__ import annotations

import shutil
import tempfile
import time
from collections import Counter, defaultdict
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from typing import Any

import numpy as np
from scipy.ndimage import distance_transform_edt

from service.core.request import FieldError, MatchParams, RequestError
from service.pipeline import matching_cost, pyramid
from service.pipeline.disparity import winner_take_all_blocks
from service.pipeline.filters import median, weighted_median
from service.pipeline.intervals import interval_dtype, propagate
from service.pipeline.kernels import KERNELS, KernelsError, resolve, thread_share
from service.pipeline.noise import check_ramp, noise_ratio, noise_scale
from service.pipeline.seams import SeamStore, keep_blocks, kept_blocks
from service.pipeline.sgm import DIRECTIONS_4, DIRECTIONS_8, PathState, Penalties, aggregate_blocks, vertical_states
from service.pipeline.validation import fill_invalid, left_right_check
from service.pipeline.volume import INVALID, INVALID_THRESHOLD, ROW_BLOCK, RowBlock, block_spans

Progress = Callable[[float, str], None]

#: NCC levels' penalties, tuned on the four Middlebury pairs for the NCC cost
NCC_PENALTIES = Penalties.edge_adaptive(p1=0.4, p2=1.0, beta=0.1, floor=0.3)
#: an NCC full-resolution level's penalty factor against its pair's ``noise.noise_ratio``
#: (``noise.noise_scale``): 1 on every clean pair at hand, up to ``max`` where noise drowns the
#: texture (docs/history/status.md, "Noise-adaptive aggregation")
NCC_NOISE_ADAPTIVE = {"from": 0.55, "to": 0.75, "max": 4.0}
#: learned levels' penalties for a model whose card records none (the NCC values)
UNTUNED_LEARNED_PENALTIES = NCC_PENALTIES
#: occlusion threshold of a learned similarity whose card records none
UNCALIBRATED_OCCLUSION_SIMILARITY = 0.65
#: the narrowest NCC level whose two views run in two threads with the NumPy kernels: narrower,
#: NumPy's many short calls hand the GIL back and forth and two threads are slower than one
#: (``python -m benchmarks.view_threads``)
THREADED_VIEWS_MIN_WIDTH = 640


class ConfigError(RequestError):
    """A MatchConfig field out of its range; ``field`` names it."""


#: the fields a request sets (``MatchParams``), checked by its schema
REQUEST_FIELDS = ("similarity", "precision", "levels", "learned_levels", "p1", "p2", "p2_mode")


@dataclass(frozen=True)
class MatchConfig:
    """Parameters of the matcher (disparities in pixels of the level they apply to); checked
    when built (``ConfigError``). Derive variants with ``dataclasses.replace``."""

    model: str = "ncc"
    #: learned similarity: cosine, mlp, or fused (see ``service.core.choices``)
    similarity: str = "cosine"
    #: learned feature graph: fp32 (default) or int8 (static QDQ quantisation)
    precision: str = "fp32"
    #: MLP similarity through its split graphs (first layer once per pixel); no faster
    #: (``python -m benchmarks.learned_speed --methods msaff/mlp msaff/mlp+split``)
    mlp_split: bool = False
    #: pyramid levels (0 = full resolution, k = 1/2^k) that use the learned model; None: the
    #: paper's split, 0 .. fine_from (1/4 to full resolution), NCC above
    learned_levels: tuple[int, ...] | None = None
    #: onnxruntime threads (None: DEEPSIM_THREADS or the CPUs this process may use)
    threads: int | None = None
    #: match a level's two views in two threads (True) or one after the other (False); None:
    #: threads where they pay, on levels whose cost runs a network or at least
    #: ``THREADED_VIEWS_MIN_WIDTH`` wide (``python -m benchmarks.view_threads``)
    view_threads: bool | None = None
    #: NCC window at the coarse levels (index > ``fine_from``: 1/8 and coarser, the paper's NCC
    #: levels) and at the fine ones (where the learned cost goes; with SGM on top a 3 x 3 NCC
    #: measured best there: ``make eval``)
    window: int = 7
    fine_window: int = 3
    fine_from: int = 2
    penalties: Penalties = field(default_factory=lambda: NCC_PENALTIES)
    #: an NCC full-resolution level's penalties times ``noise.noise_scale`` of its pair's
    #: ``noise.noise_ratio`` under this ramp ({"from", "to", "max"}; None: as given whatever the
    #: pair); coarser levels, where downsampling averages the noise, keep theirs
    ncc_noise_adaptive: dict | None = field(default_factory=lambda: dict(NCC_NOISE_ADAPTIVE))
    #: penalties at the levels that use a learned cost; None: those tuned for the model and its
    #: similarity, recorded in its card (``sgm``), else ``UNTUNED_LEARNED_PENALTIES``
    learned_penalties: Penalties | None = None
    #: overrides of P1, P2 (the adaptive form's edge shape kept) and the P2 mode (adaptive or
    #: constant) at every level, on top of ``penalties`` and the learned levels' penalties
    p1: float | None = None
    p2: float | None = None
    p2_mode: str | None = None
    #: SGM paths (8 or 4); a cost may ask for its own (``sgm_directions``: the fused cost's card)
    directions: int = 8
    levels: int | None = None
    max_coarse_range: int = 32
    min_coarse_size: int = 64
    dilate_disp: int = 7
    dilate_plane: int = 3
    #: the interval's upper (nearer) bound takes the coarse maximum over this radius instead
    #: (px at the finer level; None: ``dilate_plane``): at a depth jump the coarse level pulls
    #: a foreground's edge in, and the truth of its fine pixels lies above their interval
    dilate_plane_up: int | None = 6
    #: the upper bound also takes the coarse level's raw winners (before the left-right fill)
    #: at the pixels whose check failed: the fill gives an occluded pixel the background and a
    #: mismatched one a median, and a foreground edge it took would otherwise fall out of the
    #: finer intervals (``intervals.propagate``'s ``flagged_raw``)
    upper_from_raw: bool = True
    lr_threshold: float = 1.0
    #: at learned levels, a pixel that passes the left-right check but whose similarity at the
    #: chosen disparity is under this is marked occluded too (0 turns it off). None: the
    #: threshold calibrated for the model and similarity (the card's ``occlusion`` entry, chosen
    #: by the occlusion F1 on a generated validation set that neither training nor evaluation
    #: uses: ``python -m benchmarks.calibrate_occlusion``), else ``UNCALIBRATED_OCCLUSION_SIMILARITY``
    learned_occlusion_similarity: float | None = None
    median_size: int = 5
    #: each level's final filter: a joint weighted median guided by the grey image
    #: (``filters.weighted_median``: window radius px, grey scale in 0..1 units, distance scale
    #: px) instead of the plain ``median_size`` median. Chosen on tsukuba, venus, teddy and the
    #: generated validation set, never cones (``python -m benchmarks.eval_middlebury``)
    weighted_median: bool = True
    wm_radius: int = 3
    wm_sigma_grey: float = 0.03
    wm_sigma_px: float = 4.0
    fill_occlusions: bool = True
    fill_mismatches: bool = True
    memory_budget_mb: float = 2048.0
    #: disk (MiB, both views) the costs of a level cut into strips may take between its upward
    #: pass and its strips (none are held in memory); what does not fit is computed twice (0:
    #: all of them). Half the temporary folder's free space at most
    cost_cache_mb: float = 8192.0
    #: rows computed above and below each strip's own (its filter's window; SGM's paths cross
    #: strips exactly): at least the filter's radius
    strip_margin: int = 16
    #: the widest search interval of a pixel, candidates at its level: wider ones (isolated
    #: pixels beside a large depth jump) are narrowed around their middle, and each level's
    #: metadata counts them (``capped_pixels``)
    max_band: int = 256
    #: the hot loops' implementation: numpy (the reference) or numba (compiled, the same maps);
    #: None: ``DEEPSIM_KERNELS``, else numba where it runs (``service.pipeline.kernels``)
    kernels: str | None = None

    def __post_init__(self) -> None:
        problems = []
        if self.kernels is not None and self.kernels not in KERNELS:
            problems.append(("kernels", f"kernels must be one of {', '.join(KERNELS)}, not {self.kernels!r}"))
        if self.directions not in (4, 8):
            problems.append(("directions", f"SGM directions must be 4 or 8, not {self.directions}"))
        for name in ("window", "fine_window", "median_size"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1 or v % 2 == 0:
                problems.append((name, f"{name} must be an odd number of pixels (1, 3, 5, ...), not {v!r}"))
        if self.memory_budget_mb is not None and not self.memory_budget_mb > 0:
            problems.append(
                ("memory_budget_mb", f"memory_budget_mb must be greater than 0, not {self.memory_budget_mb}")
            )
        for pen_name in ("penalties", "learned_penalties"):
            pen = getattr(self, pen_name)
            if pen is not None and not (pen.p1 >= 0 and pen.p2 >= 0):
                problems.append((pen_name, f"{pen_name}: P1 and P2 must be 0 or more"))
        if self.view_threads not in (None, True, False):
            problems.append(("view_threads", f"view_threads must be true, false or unset, not {self.view_threads!r}"))
        if self.max_band < 1:
            problems.append(("max_band", f"max_band must be at least 1, not {self.max_band}"))
        for name in (
            "dilate_disp",
            "dilate_plane",
            "dilate_plane_up",
            "strip_margin",
            "max_coarse_range",
            "min_coarse_size",
            "cost_cache_mb",
        ):
            value = getattr(self, name)
            if value is not None and value < 0:
                problems.append((name, f"{name} must be 0 or more"))
        if self.lr_threshold < 0:
            problems.append(("lr_threshold", "lr_threshold must be 0 or more"))
        if not isinstance(self.wm_radius, int) or not 1 <= self.wm_radius <= 15:
            problems.append(("wm_radius", f"wm_radius must be 1 to 15 pixels, not {self.wm_radius!r}"))
        for name in ("wm_sigma_grey", "wm_sigma_px"):
            if not getattr(self, name) > 0:
                problems.append((name, f"{name} must be greater than 0, not {getattr(self, name)}"))
        if self.ncc_noise_adaptive is not None:
            try:
                check_ramp(self.ncc_noise_adaptive)
            except ValueError as e:
                problems.append(("ncc_noise_adaptive", f"ncc_noise_adaptive: {e}"))
        errors = [FieldError(f, m) for f, m in problems]
        try:  # the fields a request may set are checked by the request schema, its messages too
            MatchParams.parse({name: getattr(self, name) for name in REQUEST_FIELDS})
        except RequestError as exc:
            errors += exc.errors
        if errors:
            raise ConfigError(errors)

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
    timings: dict[str, float] = defaultdict(float)
    t0 = time.perf_counter()
    top = plan[0].index
    pyr: list[list | None] = [pyramid.build(left, lv, top), pyramid.build(right, rv, top)]
    # the pyramid holds what the levels need: the caller's images go when the caller lets them
    del left, right
    timings["pyramid"] += time.perf_counter() - t0
    # Work is roughly proportional to pixels x band: coarse levels weigh little.
    weights = np.array([lvl.shape[0] * lvl.shape[1] for lvl in plan], float)
    weights /= weights.sum()
    done = 0.0
    disp = disp_r = raw = raw_r = None
    out = None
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
            t = time.perf_counter()
            args = (
                lvl.shape,
                lvl.disp_min,
                lvl.disp_max,
                config.dilate_disp,
                config.dilate_plane,
                config.dilate_plane_up,
            )
            assert disp_r is not None  # set with disp by the level above
            lo, hi = propagate(disp, *args, flagged_raw=raw)
            lo_r, hi_r = propagate(disp_r, *args, flagged_raw=raw_r)
            disp = disp_r = raw = raw_r = out = None  # the coarser level's maps, read for the last time
            timings["intervals"] += time.perf_counter() - t
        # The right view is matched as a left view in mirrored images: mirrored right (x', y)
        # matches mirrored left (x' - d, y) with the same d, so one code path serves both.
        capped = cap_band(lo, hi, ok_l, config.max_band) + cap_band(lo_r, hi_r, ok_r, config.max_band)
        window = config.window if lvl.index > config.fine_from else config.fine_window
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
        pen = _penalties(config, lvl.matcher, cost, noise_factor)
        tau = 0.0 if lvl.matcher == "ncc" else _occlusion_similarity(config, cost)
        views = (
            _View(cost, img_l, img_r, ok_l, lo, hi, pen, tau),
            _View(cost_r, img_r[:, ::-1], img_l[:, ::-1], ok_r[:, ::-1], lo_r[:, ::-1], hi_r[:, ::-1], pen, tau),
        )
        widest = int(max(views[0].row_band.max(), views[1].row_band.max()))
        out = _match_level(views, config, timings, level_progress, last=i == len(plan) - 1)
        plan[i] = lvl = replace(
            lvl,
            penalties=asdict(pen),
            widest_band=widest,
            capped_pixels=capped,
            strips=out[5],
            aggregation_scale=getattr(cost, "aggregation_scale", None),
        )
        done += weights[i]
        disp, disp_r = out[0], out[4]
        raw, raw_r = out[6], out[7]  # the raw winners where the check failed (None at level 0, or off)
        if trace is not None:
            trace.append({"index": lvl.index, "lo": lo, "hi": hi, "valid": ok_l, "disparity": disp})
        # nothing of this level but its maps is needed by the next one
        del views, cost, cost_r, img_l, img_r, ok_l, ok_r, lo, hi, lo_r, hi_r
    assert out is not None
    disp, sim, occ, mism = out[:4]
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


def _penalties(
    config: MatchConfig, matcher: str, cost: matching_cost.MatchingCost, noise_factor: float = 1.0
) -> Penalties:
    """The SGM penalties of a level: the configured NCC ones (times ``noise_factor``), or for a
    learned cost the configured ones, else those tuned for the model (its card), else the untuned
    default; then the config's P1, P2 and P2-mode overrides."""
    if matcher == "ncc":
        pen = config.penalties
        if noise_factor != 1.0:
            pen = pen.scaled(noise_factor)
    elif config.learned_penalties is not None:
        pen = config.learned_penalties
    else:
        pen = card_penalties(getattr(cost, "tuned_penalties", None))
    if config.p1 is not None:
        pen = replace(pen, p1=config.p1)
    if config.p2 is not None:
        pen = pen.with_p2(config.p2)
    if config.p2_mode is not None:
        pen = replace(pen, adaptive=config.p2_mode == "adaptive")
    return pen


def _occlusion_similarity(config: MatchConfig, cost: matching_cost.MatchingCost) -> float:
    """The learned levels' occlusion threshold: the configured one, else the card's, else the
    uncalibrated default."""
    if config.learned_occlusion_similarity is not None:
        return config.learned_occlusion_similarity
    tau = getattr(cost, "occlusion_similarity", None)
    return UNCALIBRATED_OCCLUSION_SIMILARITY if tau is None else float(tau)


def card_penalties(tuned: dict | None) -> Penalties:
    """Learned levels' penalties from a card's tuned entry (``ModelCard.sgm_penalties``), or the
    untuned default when it has none."""
    return Penalties(**tuned) if tuned else UNTUNED_LEARNED_PENALTIES


#: bytes per candidate cell of a strip (at its widest row-block band), both views together: each
#: view's row blocks of costs, SGM's sums, the horizontal paths' (W, K, rows) copies of costs and
#: sums (at most half the cells at a time), and their temporaries; fitted to peak RSS
#: (``python -m benchmarks.memory_large --calibrate``)
STRIP_BYTES_PER_CELL = 32
#: bytes per pixel of a strip besides its cells: disparities, masks, SGM's per-row work arrays
STRIP_BYTES_PER_PIXEL = 96
#: the fewest rows a strip has, whatever the budget
MIN_STRIP_ROWS = 16


def strip_bytes(rows: int, width: int, band: int, extra_per_pixel: int = 0, extra_per_cell: int = 0) -> int:
    """Memory of one strip of ``rows`` x ``width`` pixels and ``band`` candidates (bytes)."""
    return rows * width * (band * (STRIP_BYTES_PER_CELL + extra_per_cell) + STRIP_BYTES_PER_PIXEL + extra_per_pixel)


def strip_margin(config: MatchConfig) -> int:
    """Rows computed above and below a strip's own: at least the final filter's radius."""
    return max(config.strip_margin, config.wm_radius if config.weighted_median else config.median_size // 2)


#: upward SGM paths whose state a strip's lower edge keeps (8 paths: three upward; 4: one), each
#: (K, W) float32 per view: ``_upward_states`` holds them for the whole level
UPWARD_PATHS = {8: 3, 4: 1}


def seam_bytes(strips: int, width: int, band: int, directions: int = 8) -> int:
    """Memory of the upward paths' states a level of ``strips`` row strips holds (both views)."""
    return 2 * max(0, strips - 1) * UPWARD_PATHS[directions] * band * width * 4


def plan_strips(
    row_band: np.ndarray, width: int, budget_mb: float, margin: int, extra_per_pixel: int = 0, extra_per_cell: int = 0
) -> list[tuple[int, int, int, int]]:
    """Row strips (r0, r1, e0, e1) of a level: the core rows [r0, r1) and the rows computed
    with their margins [e0, e1). Each strip is sized from the widest band of its own rows
    (``row_band``, per image row: its row block's band), so a wide interval costs its own rows
    only; the whole level is one strip, without margins, when it fits ``budget_mb``. Strips and
    margins start on whole row blocks (``volume.ROW_BLOCK``), so that a strip's blocks are the
    level's."""
    h = len(row_band)
    budget = budget_mb * 2**20
    if strip_bytes(h, width, int(row_band.max()), extra_per_pixel, extra_per_cell) <= budget:
        return [(0, h, 0, h)]
    margin = ROW_BLOCK * -(-margin // ROW_BLOCK)
    strips = []
    r0 = 0
    while r0 < h:
        e0 = max(0, r0 - margin)
        ends = np.minimum(h, np.arange(r0 + 1, h + 1) + margin)  # e1 for r1 = r0 + 1 .. h
        bands = np.maximum.accumulate(row_band[e0:])[ends - e0 - 1]
        cost = (
            (ends - e0)
            * width
            * (bands * (STRIP_BYTES_PER_CELL + extra_per_cell) + STRIP_BYTES_PER_PIXEL + extra_per_pixel)
        )
        fits = np.flatnonzero(cost <= budget)
        n = max(MIN_STRIP_ROWS, int(fits[-1]) + 1 if fits.size else 0)
        r1 = min(h, r0 + max(ROW_BLOCK, n // ROW_BLOCK * ROW_BLOCK))
        strips.append((r0, r1, e0, min(h, r1 + margin)))
        r0 = r1
    return strips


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
class _View:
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


def _directions(view: _View, config: MatchConfig) -> tuple[tuple[int, int], ...]:
    paths = getattr(view.cost, "sgm_directions", None) or config.directions
    return DIRECTIONS_8 if paths == 8 else DIRECTIONS_4


def _cost_blocks(view: _View, rows: slice, timings: dict[str, float]) -> list[RowBlock]:
    t = time.perf_counter()
    f0 = view.cost.feature_seconds
    vol = view.cost.blocks(rows, view.lo[rows], view.hi[rows])
    features = view.cost.feature_seconds - f0  # learned costs: network inference, apart from similarity
    if features:
        timings["features"] += features
    timings["cost"] += time.perf_counter() - t - features
    return vol


def _wta(
    view: _View,
    rows: slice,
    config: MatchConfig,
    timings: dict[str, float],
    enter: dict[int, PathState] | None = None,
    keep: dict[int, set[int]] | None = None,
    cached: SeamStore | None = None,
):
    """Cost volume, SGM and winner-take-all of one view over ``rows``; the vertical paths enter
    with ``enter`` and the states at ``keep`` are returned (``aggregate_blocks``). The cost
    blocks come from ``cached`` when it holds them all."""
    t = time.perf_counter()
    vol = kept_blocks(cached, rows) if cached is not None else None
    timings["cost"] += time.perf_counter() - t
    if vol is None:
        vol = _cost_blocks(view, rows, timings)
    t = time.perf_counter()
    other = view.other if view.penalties.edges else None
    kept: dict[tuple[int, int], PathState] = {}
    blocks = aggregate_blocks(
        vol,
        view.penalties,
        view.guide,
        _directions(view, config),
        other,
        rows.start,
        enter,
        keep,
        kept,
        view.cost.kernels,
    )
    timings["sgm"] += time.perf_counter() - t
    t = time.perf_counter()
    d, has = winner_take_all_blocks(blocks, view.lo[rows].shape, view.cost.kernels)
    timings["disparity"] += time.perf_counter() - t
    return vol, d, has, kept


#: the share of a level cut into strips that its progress gives the upward pass, which computes
#: the costs the strips then read back (kept on disk), and within that pass the share of the
#: fused cost's planning scans: roughly their times on the 1024^2 aerial pair
UPWARD_SHARE, PLAN_SHARE = 0.6, 0.3


def _upward_states(
    view: _View,
    strips: list[tuple[int, int, int, int]],
    config: MatchConfig,
    timings: dict[str, float],
    report: Progress | None = None,
) -> tuple[SeamStore, SeamStore]:
    """The upward paths' state at the row below each strip (``e1``), from one upward scan over
    the level's strip cores, bottom first, as far up as the highest such row: what each strip's
    upward paths enter with, so that strips give the sums of one pass over the level. Costs
    the upward paths twice below that row; the states take at most ``seams.SEAM_SHARE`` of the
    budget in memory (half for each view), the rest waits on disk. The cost blocks computed
    here are kept for the strips that read them (``_cost_cache``); those that do not fit are
    computed again there. The view's cost is told the rows it will be asked for first
    (``plan_rows``: the cores here, then the strips with their margins). ``report`` (fraction
    of this pass, stage) hears of its progress, the planning's and each strip's steps. Returns
    (the states, the cost blocks)."""
    want = {e1 for *_, e1 in strips if e1 < view.guide.shape[0]}
    other = view.other if view.penalties.edges else None
    budget = config.memory_budget_mb * 2**20 / 2
    t = time.perf_counter()
    cores = [slice(r0, r1) for r0, r1, _, _ in strips]
    requests = cores + [slice(e0, e1) for *_, e0, e1 in strips]
    if report is not None:
        report(0.0, "planning the strips")
        view.cost.on_step = lambda f, stage: report(PLAN_SHARE * f, f"planning the strips: {stage}")
    view.cost.plan_rows(view.lo, view.hi, requests, cores, budget, _cache_disk_bytes(config))
    timings["cost"] += time.perf_counter() - t
    states = SeamStore(budget)
    costs = _cost_cache(config)
    reads = Counter(r for *_, e0, e1 in strips for r in range(e0, e1, ROW_BLOCK))
    state = None
    highest = min(want, default=view.guide.shape[0])
    for done, (r0, r1, _, _) in enumerate(strips[::-1]):
        rows = slice(r0, r1)
        if report is not None:

            def step(f: float, stage: str, done: int = done, r0: int = r0, r1: int = r1) -> None:
                share = PLAN_SHARE + (1 - PLAN_SHARE) * (done + f) / len(strips)
                report(share, f"rows {r0}-{r1}: {stage}")

            view.cost.on_step = step
            step(0.0, "costs")
        blocks = _cost_blocks(view, rows, timings)
        t = time.perf_counter()
        mine = {r for r in want if r0 <= r < r1}
        if r1 > highest:  # above the highest row whose state is read, the scan has no use
            got = vertical_states(
                blocks,
                view.penalties,
                view.guide,
                _directions(view, config),
                other,
                r0,
                -1,
                state,
                mine | {r0},
                view.cost.kernels,
            )
            state = got.get(r0)
            for r in mine:
                states.put(r, got[r])
        timings["sgm"] += time.perf_counter() - t
        t = time.perf_counter()
        keep_blocks(costs, blocks, r0, reads=reads.__getitem__)
        timings["cost"] += time.perf_counter() - t
    view.cost.on_step = None
    return states, costs


def _cache_disk_bytes(config: MatchConfig) -> float:
    """One view's disk allowance for a level's kept costs: half of ``cost_cache_mb`` and of the
    temporary folder's free space."""
    try:
        free = shutil.disk_usage(tempfile.gettempdir()).free
    except OSError:
        free = 0
    return min(config.cost_cache_mb * 2**20, free / 2) / 2


def _cost_cache(config: MatchConfig) -> SeamStore:
    """One view's store of a level's cost blocks between the upward pass and the strips: on
    disk (none held in memory: the budget is the strips'), within ``_cache_disk_bytes``."""
    return SeamStore(0, _cache_disk_bytes(config))


def _finish(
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
        d = fill_invalid(d, occluded, mismatched if config.fill_mismatches else np.zeros_like(mismatched), ok)
    if config.weighted_median:
        d = weighted_median(d, guide, config.wm_radius, config.wm_sigma_grey, config.wm_sigma_px)
    else:
        d = median(d, config.median_size)
    d[~ok] = np.nan
    return d


#: rows above and below a run of rows with missing pixels in which ``fill_missing`` looks for values
FILL_REACH = 64


def fill_missing(d: np.ndarray, ok: np.ndarray, prior: Callable[[slice], np.ndarray]) -> None:
    """Give the valid pixels still NaN (``_finish``) the value of the nearest pixel that has one,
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


def _similarity_at(blocks: list[RowBlock], d: np.ndarray, cost) -> np.ndarray:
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


def _match_level(
    views: tuple[_View, _View], config: MatchConfig, timings: dict[str, float], progress: Progress, last: bool = False
):
    """Disparity, similarity, occlusion, mismatch of the left view, the right view's disparity,
    the number of row strips of one level, computed in row strips, and each view's raw winners
    at the pixels whose left-right check failed (NaN elsewhere; ``intervals.propagate``'s
    ``flagged_raw``). At the ``last`` (full-resolution) level nothing reads the right disparity
    after the left-right check, so it is neither filled, filtered nor kept, and nothing reads
    the raw winners (None; None too without ``MatchConfig.upper_from_raw``)."""
    left, right = views
    w = left.guide.shape[1]
    row_band = np.maximum(left.row_span, right.row_span)
    strips = plan_strips(
        row_band, w, config.memory_budget_mb, strip_margin(config), left.cost.bytes_per_pixel, left.cost.bytes_per_cell
    )
    threads = _views_in_threads(left, config)
    t_left: dict[str, float] = defaultdict(float)
    t_right: dict[str, float] = defaultdict(float)
    up = ((SeamStore(0), SeamStore(0)), (SeamStore(0), SeamStore(0)))
    strips_progress = progress
    if len(strips) > 1:  # SGM's paths cross the strips as one pass over the level would

        def up_step(f: float, stage: str) -> None:
            progress(UPWARD_SHARE * f, f"upward pass, {stage}")

        up = _both(
            threads,
            partial(_upward_states, left, strips, config, t_left, up_step),  # one view reports
            partial(_upward_states, right, strips, config, t_right),
            config.kernels,
        )

        def strips_progress(f: float, stage: str) -> None:
            progress(UPWARD_SHARE + (1 - UPWARD_SHARE) * f, stage)

    try:
        return _match_strips(views, strips, up, config, timings, t_left, t_right, strips_progress, last, threads)
    finally:
        for stores in up:
            for store in stores:
                store.close()
        for view in views:
            view.cost.end_rows()


def _views_in_threads(view: _View, config: MatchConfig) -> bool:
    """Whether a level's two views run in two threads (``MatchConfig.view_threads``): by default
    where a network's work (onnxruntime holds no GIL), the compiled kernels (one call per block,
    without the GIL) or long NumPy calls leave room for both."""
    if config.view_threads is not None:
        return config.view_threads
    if view.cost.kernels == "numba":
        return True
    return view.cost.name != "ncc" or view.guide.shape[1] >= THREADED_VIEWS_MIN_WIDTH


def _both(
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


def _match_strips(
    views: tuple[_View, _View],
    strips: list[tuple[int, int, int, int]],
    up: tuple[tuple[SeamStore, SeamStore], tuple[SeamStore, SeamStore]],
    config: MatchConfig,
    timings: dict[str, float],
    t_left: dict[str, float],
    t_right: dict[str, float],
    progress: Progress,
    last: bool,
    threads: bool = True,
):
    """``_match_level``'s strips, top to bottom, each view's upward paths entering from ``up``
    (per view: the upward states and the cost blocks of ``_upward_states``)."""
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
        (vol, d, has, kept_l), (vol_r, dm, has_m, kept_r) = _both(
            threads,
            partial(_wta, left, ext, config, t_left, enter[0], keep, up[0][1]),
            partial(_wta, right, ext, config, t_right, enter[1], keep, up[1][1]),
            config.kernels,
        )
        down = [{1: kept[(1, seam)]} if (1, seam) in kept else {} for kept in (kept_l, kept_r)]
        for part in (t_left, t_right):
            for key, v in part.items():
                timings[key] += v
            part.clear()
        left.cost.on_step = None
        progress((r0 + 0.9 * (r1 - r0)) / h, f"rows {r0}-{r1} of {h}: both views matched")
        t = time.perf_counter()
        dr, has_r = dm[:, ::-1], has_m[:, ::-1]
        ok, ok_r = left.valid[ext], right.valid[ext][:, ::-1]
        o, m = left_right_check(d, dr, config.lr_threshold)
        o |= ok & ~has
        o_r, m_r = left_right_check(dm, d[:, ::-1], config.lr_threshold)
        o_r = o_r[:, ::-1] | (ok_r & ~has_r)
        if left.occlusion_similarity > 0:  # learned levels: no convincing match is an occlusion too
            tau = left.occlusion_similarity
            o |= ok & has & ~m & (_similarity_at(vol, d, left.cost) < tau)
            o_r |= ok_r & has_r & ~m_r[:, ::-1] & (_similarity_at(vol_r, dm, right.cost) < tau)[:, ::-1]
        if flagged is not None and flagged_r is not None:
            flagged[r0:r1] = np.where((o | m)[core], d[core], np.nan)
            flagged_r[r0:r1] = np.where((o_r | m_r[:, ::-1])[core], dr[core], np.nan)
        d = _finish(d, o, m, ok, left.guide[ext], config)
        if not last:
            dr = _finish(dr, o_r, m_r[:, ::-1], ok_r, right.guide[ext][:, ::-1], config)
        s = _similarity_at(vol, d, left.cost)
        disp[r0:r1] = d[core]
        if disp_r is not None:
            disp_r[r0:r1] = dr[core]
        sim[r0:r1] = np.clip(s[core], 0.0, 1.0)
        occ[r0:r1] = o[core] & ok[core]
        mism[r0:r1] = m[core] & ok[core]
        timings["validation"] += time.perf_counter() - t
        progress(r1 / h, f"rows {r0}-{r1} of {h}: checked and filled")
    t = time.perf_counter()
    fill_missing(disp, left.valid, left.prior)
    if disp_r is not None:
        fill_missing(disp_r, right.valid[:, ::-1], lambda rows: right.prior(rows)[:, ::-1])
    timings["validation"] += time.perf_counter() - t
    return disp, sim, occ, mism, disp_r, len(strips), flagged, flagged_r
