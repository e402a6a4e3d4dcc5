"""What a match will hold and take, before it runs: peak resident memory and seconds.

The model follows the matcher: a fixed part (interpreter, NumPy, SciPy, onnxruntime, the
models' sessions), a whole-image part (inputs, pyramid, per-level images, intervals, the cost's
prepared arrays, learned features, output maps) that grows with the pixels, and the strip part
that ``memory_budget_mb`` bounds (``strips.plan_strips``, ``STRIP_BYTES_PER_CELL``). The
constants are fitted to peak RSS measured on this project's CPU machines; refit them with
``python -m benchmarks.memory_large --calibrate``, which prints the estimate beside the measured
peak for each run.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from service.pipeline.matching_cost.census import Census
from service.pipeline.matching_cost.learned import LearnedCost
from service.pipeline.matching_cost.ncc import ZeroMeanNCC
from service.pipeline.matching_cost.pixelwise import BirchfieldTomasi

#: interpreter, NumPy, SciPy, onnxruntime and the image libraries, loaded (MiB)
BASE_MB = 105.0
#: numba, llvmlite and the compiled kernels, loaded, where the numba kernels run (MiB; the
#: resident peak of ``deepsim warmup`` over an import of the matcher alone)
NUMBA_MB = 125.0


def base_mb(kernels: str | None) -> float:
    """The fixed memory of a process that matches with ``kernels`` (``kernels.expected``'s: the
    planning process need not load numba)."""
    from service.pipeline.kernels import expected

    return BASE_MB + (NUMBA_MB if expected(kernels) == "numba" else 0.0)


#: a learned model's sessions and their arenas (MiB)
LEARNED_FIXED_MB = 250.0
#: a fusion classifier's session alone, for a fusion that reads no cosine and so loads no feature
#: graph (MiB): ``python -m benchmarks.memory_large --sizes 128 --disp-min -16 --disp-max 16`` with
#: ``--model ncc`` and with ``--model msaff --similarity fused --learned-levels 0``, the difference
#: of their peaks with a margin
FUSION_FIXED_MB = 60.0
#: what the views' heaps keep free beside a learned level's strips (MiB; ``service.core.allocator``
#: keeps a strip's freed blocks under 32 MiB for its next ones): the 768^2 default of
#: tests/pipeline/test_nodata.py peaked 60 to 145 MiB higher than with every block mapped afresh
HEAP_KEPT_MB = 96.0
#: whole-image bytes per full-resolution pixel of an NCC match at its finest level: both views'
#: masks and nodata-filled images, their int16 intervals and the output maps (about 28), and what
#: the allocator keeps of the levels and the reading before them (``service.core.allocator``)
WHOLE_BYTES_PER_PIXEL = 33.0
#: bytes per level pixel of the whole-level features of both views (float32, 64 channels), held
#: for learned levels up to ``WHOLE_FEATURE_SIDE`` px per side
LEARNED_BYTES_PER_LEVEL_PIXEL = 2 * 64 * 4 + 200.0
WHOLE_FEATURE_SIDE = 1024
#: bytes per level pixel while those whole-level features are inferred, before any strip: one
#: view's activations in onnxruntime (1600-1800 alone, MS-AFF at 256^2 to 1024^2) beside the other
#: view's features (256) and what the arena keeps; fitted to the peaks of ``python -m
#: benchmarks.memory_large --sizes 1024 --model msaff --similarity fused --learned-levels 0
#: --memory-mb 64 --nodata`` and of the 768^2 cosine match in tests/pipeline/test_nodata.py
LEARNED_INFERENCE_BYTES_PER_LEVEL_PIXEL = 2100.0
#: the widest interval of a row assumed at levels below the top (candidates; the top level uses
#: its whole range): typical of scenes with depth jumps, capped by ``MatchConfig.max_band``
TYPICAL_ROW_BAND = 96
#: seconds per megapixel of the full-resolution image, per matcher of the finest level, on this
#: project's 2-CPU machines (the slower, AVX2-only one): ``python -m benchmarks.learned_speed
#: --methods ncc msaff/cosine:paper msaff/fused:0 msaff/fused:paper --repeats 2``
#: (docs/history/learned-cost-fusion.md, "Three members"; fused: the shipped classifier, the
#: mean of both level sets); ncc and mlp from older runs
SECONDS_PER_MP = {"ncc": 13.0, "cosine": 35.0, "mlp": 90.0, "fused": 44.0}
#: the share of a level's time its upward pass adds when it runs in several strips, beside the
#: rows of the strips' margins (``python -m benchmarks.memory_large --sizes 2048``, before and
#: after the pass)
UPWARD_PASS_SHARE = 0.05


@dataclass
class LevelEstimate:
    index: int
    shape: tuple[int, int]
    matcher: str
    band: int
    strips: int
    peak_mb: float

    def as_dict(self) -> dict:
        return {
            "index": self.index,
            "shape": list(self.shape),
            "matcher": self.matcher,
            "band": self.band,
            "strips": self.strips,
            "peak_memory_mb": round(self.peak_mb, 1),
        }


@dataclass
class Estimate:
    """Peak resident memory (MiB) and wall time (s) of a match, and the levels behind them."""

    peak_memory_mb: float
    seconds: float
    levels: list[LevelEstimate] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {
            "peak_memory_mb": round(self.peak_memory_mb, 1),
            "seconds": round(self.seconds, 1),
            "levels": [lv.as_dict() for lv in self.levels],
        }


def estimate(shape: tuple[int, int], disp_min: int, disp_max: int, config, plan=None) -> Estimate:
    """The estimate for a pair of ``shape`` (H, W) and range [disp_min, disp_max] under
    ``config`` (a ``MatchConfig``; its model, similarity and learned levels resolved); ``plan``:
    its levels (``matcher.level_plan``), when the caller has planned them already."""
    from service.pipeline.matcher import level_plan
    from service.pipeline.seams import SEAM_SHARE
    from service.pipeline.strips import margin_rows, plan_strips, seam_bytes, strip_bytes

    if plan is None:
        plan = level_plan(config, shape, disp_min, disp_max)
    h0, w0 = shape
    whole = WHOLE_BYTES_PER_PIXEL * h0 * w0 / 2**20
    fusion = _fusion_spec(config)
    per_cell, per_pixel = _cost_bytes(fusion) if config.model != "ncc" else (0, 0)
    #: a fusion that reads no cosine never runs the feature network (its card's ``fusion.cosine``)
    runs_features = fusion is None or fusion.cosine
    fixed = base_mb(config.kernels)
    if any(lv.matcher != "ncc" for lv in plan):
        fixed += (LEARNED_FIXED_MB if runs_features else FUSION_FIXED_MB) + HEAP_KEPT_MB
    levels, peak = [], 0.0
    # each level's pixels, weighted by the rows its strips compute (margins) and the upward pass
    work = 0.0
    for i, lvl in enumerate(plan):
        h, w = lvl.shape
        band = min(lvl.disp_max - lvl.disp_min + 1 if i == 0 else TYPICAL_ROW_BAND, config.max_band)
        is_learned = lvl.matcher != "ncc"
        cell, pixel = (per_cell, per_pixel) if is_learned else (0, ZeroMeanNCC.bytes_per_pixel)
        strips = plan_strips(np.full(h, band), w, config.memory_budget_mb, margin_rows(config), pixel, cell)
        strip_mb = max(strip_bytes(e1 - e0, w, band, pixel, cell) for _, _, e0, e1 in strips)
        # the upward paths' states at the strips' edges, in memory up to SEAM_SHARE of the budget
        seams = min(seam_bytes(len(strips), w, band, config.directions), SEAM_SHARE * config.memory_budget_mb * 2**20)
        if is_learned and fusion is not None and len(strips) > 1:  # its aggregated inputs keep theirs too
            seams += min(fusion_seam_bytes(fusion, len(strips), w, band), SEAM_SHARE * config.memory_budget_mb * 2**20)
        level_mb = (strip_mb + seams) / 2**20
        computed = sum(e1 - e0 for _, _, e0, e1 in strips) / h
        work += h * w * computed * (1 + UPWARD_PASS_SHARE if len(strips) > 1 else 1)
        if is_learned and runs_features and max(h, w) <= WHOLE_FEATURE_SIDE:
            # the features are inferred whole first, then held while the strips run
            level_mb += LEARNED_BYTES_PER_LEVEL_PIXEL * h * w / 2**20
            level_mb = max(level_mb, LEARNED_INFERENCE_BYTES_PER_LEVEL_PIXEL * h * w / 2**20)
        levels.append(LevelEstimate(lvl.index, (h, w), lvl.matcher, band, len(strips), fixed + whole + level_mb))
        peak = max(peak, fixed + whole + level_mb)
    finest = plan[-1].matcher
    kind = "ncc" if finest == "ncc" else config.similarity
    # a level cut into strips computes its margins' rows too, and its costs and upward paths
    # once more (``level.upward_states``)
    seconds = SECONDS_PER_MP.get(kind, SECONDS_PER_MP["ncc"]) * h0 * w0 / 1e6
    seconds *= work / sum(lv.shape[0] * lv.shape[1] for lv in plan)
    return Estimate(peak, seconds, levels)


def max_pixels_for(memory_mb: float) -> int:
    """The pixels per image whose whole-image part fits ``memory_mb`` beside the fixed part of a
    learned model and the default strip budget (each job's own estimate is checked too)."""
    from service.pipeline.config import MatchConfig

    free = memory_mb - base_mb(None) - LEARNED_FIXED_MB - MatchConfig().memory_budget_mb
    return max(1_000_000, int(free * 2**20 / WHOLE_BYTES_PER_PIXEL))


def _fusion_spec(config):
    """The ``FusionSpec`` of a learned model's fused similarity (from its card), else None."""
    if config.model == "ncc" or config.similarity != "fused":
        return None
    from service.inference import registry
    from service.pipeline.matching_cost.fusion.spec import FusionSpec

    return FusionSpec.from_card(registry.get(config.model))


def _cost_bytes(spec) -> tuple[int, int]:
    """(bytes per cell, bytes per pixel) the cost of a learned level adds to a strip, as the
    cost classes declare them (``MatchingCost.bytes_per_cell``, ``bytes_per_pixel``): the fused
    cost's for ``spec``, else the cosine's or the MLP's."""
    if spec is not None:
        return fusion_strip_bytes(spec)
    return 0, LearnedCost.bytes_per_pixel


#: bytes per cell one view's fused cost holds besides its base volumes, at the peak of its work:
#: an aggregated input's source blocks, sums and horizontal copies, or the candidate mask, a
#: masked copy of a cost and the fused volume (``fusion_strip_bytes``; ``python -m
#: benchmarks.memory_large --sizes 1024 --model msaff --similarity fused --learned-levels 0``)
FUSED_WORK_CELL_BYTES = 8
#: the SGM work per cell and view that the matcher counts in every strip (half of
#: ``strips.STRIP_BYTES_PER_CELL``, both views): a view's cost work comes before its SGM
SGM_CELL_BYTES_PER_VIEW = 16
#: bytes per pixel of ``pixel_stats`` besides each cost's best and margin: winners, winner
#: ranges, the candidate flag and the band index of the winner
PIXEL_STATS_BYTES = 24


def fusion_strip_bytes(spec) -> tuple[int, int]:
    """(bytes per cell, bytes per pixel) a fused cost of ``spec`` adds to a strip, both views.

    Per cell: while one view's cost is computed it holds ``fusion_view_bytes`` (``base_volumes``,
    ``volume``); the two views may do so at once, and that replaces, rather than adds to, the
    SGM work the matcher counts per view (``SGM_CELL_BYTES_PER_VIEW``), which comes after a
    view's cost. Per pixel: the learned features, each NCC window's strip arrays and each
    view's ``fusion_view_bytes``."""
    view_cell, view_pixel = fusion_view_bytes(spec)
    per_cell = max(0, 2 * (view_cell - SGM_CELL_BYTES_PER_VIEW))
    learned = LearnedCost.bytes_per_pixel if spec.cosine else 0
    windows = (
        len(spec.windows) * ZeroMeanNCC.bytes_per_pixel
        + len(spec.census) * Census.bytes_per_pixel
        + spec.bt * BirchfieldTomasi.bytes_per_pixel
    )
    per_pixel = learned + windows + 4 * spec.cross_check + 2 * view_pixel
    return per_cell, per_pixel


def fusion_view_bytes(spec) -> tuple[int, int]:
    """(bytes per cell, bytes per pixel) one view's fused cost of ``spec`` holds at the peak of
    a strip's work: its base volumes and ``FUSED_WORK_CELL_BYTES`` per cell, each cost's best
    and margin and ``PIXEL_STATS_BYTES`` per pixel (``pixel_stats``)."""
    return 4 * spec.costs + FUSED_WORK_CELL_BYTES, 8 * spec.costs + PIXEL_STATS_BYTES


def fusion_seam_bytes(spec, strips: int, width: int, band: int) -> int:
    """Memory of the aggregated inputs' path states a level of ``strips`` row strips keeps
    (``FusedCost.plan_rows``, both views): each strip's core and margin requests enter with the
    downward and the upward paths' state, (paths, K, W) float32 each."""
    aggregated = len(spec.aggregated) + int(spec.aggregate_cosine)
    paths = 3 if spec.directions == 8 else 1
    return 2 * 4 * max(0, strips - 1) * aggregated * paths * band * width * 4
