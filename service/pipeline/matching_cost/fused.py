"""Learned cost fusion (after CBMV, Batsos et al. CVPR 2018): a small classifier over several
matching costs and their confidences gives the matching probability of each candidate cell.

Per cell (pixel, candidate disparity inside its interval) the inputs are, for every base cost
(zero-mean NCC at the card's windows, census at its census windows, those NCC volumes aggregated
by SGM where the card says so, and the model's cosine cost unless the spec leaves it out, when
the feature network never runs; ``FusionSpec``):

- the cell's cost, in [0, 1];
- the cell's cost minus the pixel's best cost in its band (0 at the pixel's winner);
- the pixel's margin: the best cost at least two disparities away from the winner minus the
  winner's cost (a peak-ratio confidence; 1 when the band has no such cell);

and per pixel of the left view: the grey gradient magnitude, the grey standard deviation over
5 x 5 and the distance to the nearest strong grey edge (clipped at ``EDGE_DISTANCE_CLIP`` px,
divided by it), and where the spec asks (``FusionSpec.noise_input``) the share of that standard
deviation the pair's sensor noise explains (``noise.pair_noise``); per cell, its place between the
lowest and highest cosine winners nearby and the right image's edge distance at x - d
(``fusion_inputs``). The classifier is an ONNX graph
shipped with the model (``fusion`` in its card); it reads ``inputs`` (F, N) float32 (one input
per row, one cell per column) and writes ``logits`` (N,). The cost is the match's negative
log-likelihood, -log sigmoid(logit), clipped and scaled (``NLL_SCALE``, ``NLL_CLIP``).

``fusion_inputs`` is the one definition of these inputs: the training of the classifier
(``training.fusion``) calls it on the same banded volumes the matcher computes.

A strip's inputs read rows beyond it: the aggregated volumes' vertical paths and the winner-range
window. Told the strips of a level (``FusedCost.plan_rows``), the cost gives each strip the
inputs of one pass over the level: the aggregated inputs' vertical paths enter with their state
from a downward and an upward scan ahead, and each strip's inputs are computed on the rows the
window reads too.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import distance_transform_edt, maximum_filter, minimum_filter

from service.inference import card as card_schema
from service.inference import sessions
from service.inference.registry import ModelCard, ModelError, no_feature_graph
from service.pipeline.kernels import compiled
from service.pipeline.matching_cost.base import MatchingCost
from service.pipeline.matching_cost.census import Census, check_window
from service.pipeline.matching_cost.learned import LearnedCost
from service.pipeline.matching_cost.ncc import ZeroMeanNCC
from service.pipeline.matching_cost.pixelwise import BirchfieldTomasi
from service.pipeline.noise import check_ramp, grey_deviation, noise_ratio, noise_scale, pair_noise
from service.pipeline.seams import SeamStore, keep_blocks, kept_blocks
from service.pipeline.sgm import (
    DIRECTIONS_4,
    DIRECTIONS_8,
    Penalties,
    aggregate_banded,
    aggregate_blocks,
    banded_runs,
    vertical_states,
)
from service.pipeline.volume import (
    INVALID_THRESHOLD,
    BandedVolume,
    RowBlock,
    banded_layout,
    blocks_cells,
)

#: NCC windows fused with the learned cosine (odd, pixels)
FUSION_WINDOWS = (3,)
#: grey step (images in 0..1) over which a pixel is on a strong edge
EDGE_THRESHOLD = 0.08
EDGE_DISTANCE_CLIP = 16.0
#: per-pixel context channels (gradient, 5 x 5 deviation, edge distance)
CONTEXT_CHANNELS = 3
#: SGM penalties of the aggregated NCC inputs (the NCC pipeline's: Penalties.edge_adaptive(0.4, 1.0, 0.1, 0.3))
AGGREGATION_PENALTIES: dict = {"p1": 0.4, "p2": 1.0, "adaptive": True, "alpha": 0.1, "beta": 0.1, "gamma": 0.3}
#: SGM penalties of the aggregated cosine input (those tuned for the shipped msaff cosine:
#: Penalties.edge_adaptive(0.4, 2.0, 0.02, 0.1))
COSINE_AGGREGATION_PENALTIES = {"p1": 0.4, "p2": 2.0, "adaptive": True, "alpha": 0.04, "beta": 0.02, "gamma": 0.2}
#: default window (px, odd; ``FusionSpec.range_window``) and scale (px) of the winner-range inputs
RANGE_WINDOW = 9
RANGE_SCALE = 8.0
#: scale (px) of the cross-check input, d minus the right view's cosine winner at x - d, clipped
#: to [-2, 2] in these units (2 where the right pixel is outside the image or has no candidate)
CROSS_SCALE = 4.0
#: cost of a cell: NLL_SCALE * min(-log p, NLL_CLIP), the negative log-likelihood of the match
#: (under SGM it measured far better than 1 - p, which is flat away from the peak), in units
#: comparable to the NCC cost
NLL_SCALE = np.float32(0.1)
NLL_CLIP = np.float32(6.0)
#: candidate cells per classifier call
CELLS_PER_RUN = 1 << 18
#: the shares of a strip's fused cost that its progress gives the base volumes and their
#: aggregations (up to BASE_SHARE), the per-pixel statistics (up to STATS_SHARE) and the
#: classifier's runs (the rest): roughly their times (``python -m benchmarks.fused_stages``)
BASE_SHARE, STATS_SHARE = 0.55, 0.65
#: bytes per cell one view's fused cost holds besides its base volumes, at the peak of its work:
#: an aggregated input's source blocks, sums and horizontal copies, or the candidate mask, a
#: masked copy of a cost and the fused volume (``strip_bytes_of``; ``python -m
#: benchmarks.memory_large --sizes 1024 --model msaff --similarity fused --learned-levels 0``)
FUSED_WORK_CELL_BYTES = 8
#: the SGM work per cell and view that the matcher counts in every strip (half of
#: ``strips.STRIP_BYTES_PER_CELL``, both views): a view's cost work comes before its SGM
SGM_CELL_BYTES_PER_VIEW = 16
#: bytes per pixel of ``pixel_stats`` besides each cost's best and margin: winners, winner
#: ranges, the candidate flag and the band index of the winner
PIXEL_STATS_BYTES = 24


def input_count(costs: int, cross_check: bool = False, noise_input: bool = False) -> int:
    """Classifier inputs per cell for ``costs`` base costs (and the cross-check and noise inputs)."""
    return 3 * costs + CONTEXT_CHANNELS + int(noise_input) + 3 + int(cross_check)


def strip_bytes_of(spec: FusionSpec) -> tuple[int, int]:
    """(bytes per cell, bytes per pixel) a fused cost of ``spec`` adds to a strip, both views.

    Per cell: while one view's cost is computed it holds ``view_work_bytes`` (``base_volumes``,
    ``volume``); the two views may do so at once, and that replaces, rather than adds to, the
    SGM work the matcher counts per view (``SGM_CELL_BYTES_PER_VIEW``), which comes after a
    view's cost. Per pixel: the learned features, each NCC window's strip arrays and each
    view's ``view_work_bytes``."""
    view_cell, view_pixel = view_work_bytes(spec)
    per_cell = max(0, 2 * (view_cell - SGM_CELL_BYTES_PER_VIEW))
    learned = LearnedCost.bytes_per_pixel if spec.cosine else 0
    windows = (
        len(spec.windows) * ZeroMeanNCC.bytes_per_pixel
        + len(spec.census) * Census.bytes_per_pixel
        + spec.bt * BirchfieldTomasi.bytes_per_pixel
    )
    per_pixel = learned + windows + 4 * spec.cross_check + 2 * view_pixel
    return per_cell, per_pixel


def view_work_bytes(spec: FusionSpec) -> tuple[int, int]:
    """(bytes per cell, bytes per pixel) one view's fused cost of ``spec`` holds at the peak of
    a strip's work: its base volumes and ``FUSED_WORK_CELL_BYTES`` per cell, each cost's best
    and margin and ``PIXEL_STATS_BYTES`` per pixel (``pixel_stats``)."""
    return 4 * spec.costs + FUSED_WORK_CELL_BYTES, 8 * spec.costs + PIXEL_STATS_BYTES


def seam_bytes_of(spec: FusionSpec, strips: int, width: int, band: int) -> int:
    """Memory of the aggregated inputs' path states a level of ``strips`` row strips keeps
    (``FusedCost.plan_rows``, both views): each strip's core and margin requests enter with the
    downward and the upward paths' state, (paths, K, W) float32 each."""
    aggregated = len(spec.aggregated) + int(spec.aggregate_cosine)
    paths = 3 if spec.directions == 8 else 1
    return 2 * 4 * max(0, strips - 1) * aggregated * paths * band * width * 4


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


@dataclass(frozen=True)
class FusionSpec:
    """What a fusion classifier reads (recorded in the card's ``fusion`` entry): NCC at
    ``windows``, census at ``census`` windows, then for each of ``aggregated`` (an index into
    those raw costs, NCC windows first) that volume aggregated by SGM with ``penalties`` and
    divided by the number of paths, then the cosine."""

    windows: tuple[int, ...] = FUSION_WINDOWS
    #: census windows (odd, 3 to 7 px), after the NCC windows among the raw costs
    census: tuple[int, ...] = ()
    #: Birchfield and Tomasi's one-pixel dissimilarity (``pixelwise``), after the census among
    #: the raw costs: the one expert no window carries across a depth jump
    bt: bool = False
    aggregated: tuple[int, ...] = ()
    penalties: dict = field(default_factory=lambda: dict(AGGREGATION_PENALTIES))
    #: SGM paths of the aggregated inputs (8 or 4)
    directions: int = 8
    #: also the cosine volume aggregated by SGM (with ``cosine_penalties``), before the cosine
    aggregate_cosine: bool = False
    cosine_penalties: dict = field(default_factory=lambda: dict(COSINE_AGGREGATION_PENALTIES))
    #: cells whose aggregated and cosine costs both exceed their pixel's best by more than this
    #: skip the classifier (``fusion_inputs``); inf keeps every cell
    prune: float = np.inf
    #: SGM paths of the matcher over the fused cost (None: the matcher's own): the aggregated
    #: inputs already carry 8 paths of smoothing
    sgm_directions: int | None = None
    #: one more input per cell: its left-right cross-check against the right view's cosine
    #: winners (``fusion_inputs``)
    cross_check: bool = False
    #: window (px, odd) of the winner-range inputs: how far from a depth jump a cell still sees
    #: both surfaces' cosine winners
    range_window: int = RANGE_WINDOW
    #: the model's cosine among the costs; without it the classifier fuses NCC alone (its winner
    #: ranges from the last aggregated NCC) and the feature network never runs
    cosine: bool = True
    #: one more context input per pixel: the share of its 5 x 5 grey deviation the pair's noise
    #: explains (``context_features``)
    noise_input: bool = False
    #: the aggregated inputs' penalties follow the pair's ``noise_ratio`` (``noise_scale``:
    #: ``{"from": r0, "to": r1, "max": s}``); None: as given whatever the pair
    noise_adaptive: dict | None = None

    def __post_init__(self) -> None:
        for w in self.census:
            check_window(w)
        if any(not 0 <= i < self.raw for i in self.aggregated):
            raise ValueError(
                f"aggregated {self.aggregated} must index the {self.raw} raw costs (NCC windows, then census)"
            )
        if self.range_window < 1 or self.range_window % 2 == 0:
            raise ValueError(f"range_window must be odd and positive, not {self.range_window}")
        if not self.cosine and (self.aggregate_cosine or self.cross_check):
            raise ValueError("aggregate_cosine and cross_check read the cosine, which this spec leaves out")
        if not self.cosine and not self.aggregated:
            raise ValueError("a spec without the cosine needs an aggregated NCC (its winner ranges and pruning)")
        if self.noise_adaptive is not None:
            try:
                check_ramp(self.noise_adaptive)
            except ValueError as e:
                raise ValueError(f"noise_adaptive: {e}") from None

    @classmethod
    def from_card(cls, card: ModelCard) -> FusionSpec:
        entry = card.card.get("fusion") or {}
        prune = entry.get("prune")
        return cls(
            windows=tuple(entry.get("windows", FUSION_WINDOWS)),
            census=tuple(entry.get("census", ())),
            bt=bool(entry.get("bt", False)),
            aggregated=tuple(entry.get("aggregated", ())),
            penalties=dict(entry.get("aggregation_penalties", AGGREGATION_PENALTIES)),
            directions=int(entry.get("aggregation_directions", 8)),
            prune=float(prune) if prune is not None else np.inf,
            aggregate_cosine=bool(entry.get("aggregate_cosine", False)),
            cosine_penalties=dict(entry.get("cosine_aggregation_penalties", COSINE_AGGREGATION_PENALTIES)),
            sgm_directions=entry.get("sgm_directions"),
            cross_check=bool(entry.get("cross_check", False)),
            range_window=int(entry.get("range_window", RANGE_WINDOW)),
            cosine=card.fusion_reads_features,
            noise_input=bool(entry.get("noise_input", False)),
            noise_adaptive=dict(entry["noise_adaptive"]) if entry.get("noise_adaptive") else None,
        )

    @property
    def raw(self) -> int:
        """The raw costs: NCC windows, then census windows, then BT."""
        return len(self.windows) + len(self.census) + int(self.bt)

    @property
    def costs(self) -> int:
        return self.raw + len(self.aggregated) + int(self.aggregate_cosine) + int(self.cosine)

    @property
    def inputs(self) -> int:
        """Classifier inputs per cell."""
        return input_count(self.costs, self.cross_check, self.noise_input)

    @property
    def prune_costs(self) -> tuple[int, ...]:
        """The costs a pruned cell must be hopeless in: the aggregated ones and the cosine (when
        the spec has it)."""
        return tuple(range(self.raw, self.costs)) if np.isfinite(self.prune) else ()

    def as_card(self) -> dict:
        return {
            "windows": list(self.windows),
            "census": list(self.census),
            # only when set, so that the cards and sample caches written before it still match
            **({"bt": True} if self.bt else {}),
            "aggregated": list(self.aggregated),
            "aggregation_penalties": dict(self.penalties),
            "aggregation_directions": self.directions,
            "aggregate_cosine": self.aggregate_cosine,
            "cosine_aggregation_penalties": dict(self.cosine_penalties),
            "prune": self.prune if np.isfinite(self.prune) else None,
            "cross_check": self.cross_check,
            "range_window": self.range_window,
            "cosine": self.cosine,
            # only when set, so that the cards and sample caches written before it still match
            **({"noise_input": True} if self.noise_input else {}),
            **({"noise_adaptive": dict(self.noise_adaptive)} if self.noise_adaptive else {}),
            "inputs": self.inputs,
        }


class FusedCost(MatchingCost):
    """NCC at several windows (raw, and SGM-aggregated where the spec says) and a model's
    cosine, fused by the model's classifier. With ``classifier=False`` (training) it only
    computes the inputs (``inputs``)."""

    def __init__(
        self,
        card: ModelCard,
        threads: int | None = None,
        precision: str = "fp32",
        mirrored_of: FusedCost | None = None,
        spec: FusionSpec | None = None,
        classifier: bool = True,
    ) -> None:
        if classifier and card.fusion is None:
            raise ModelError(f"model {card.name!r} ships no fusion classifier; use similarity cosine")
        self.card = card
        self.threads = threads
        self.precision = precision
        self.spec: FusionSpec = spec or (mirrored_of.spec if mirrored_of else FusionSpec.from_card(card))
        if precision == "int8" and not self.spec.cosine:
            raise no_feature_graph(card.name, precision)
        self.learned: LearnedCost | None
        if mirrored_of is None:
            self.nccs = [ZeroMeanNCC(w) for w in self.spec.windows]
            self.censuses = [Census(w) for w in self.spec.census]
            self.bts = [BirchfieldTomasi()] if self.spec.bt else []
            self.learned = LearnedCost(card, "cosine", threads, precision=precision) if self.spec.cosine else None
        else:
            self.nccs = [c.mirror() for c in mirrored_of.nccs]
            self.censuses = [c.mirror() for c in mirrored_of.censuses]
            self.bts = [c.mirror() for c in mirrored_of.bts]
            self.learned = mirrored_of.learned.mirror() if mirrored_of.learned is not None else None
        self.classifier = classifier
        # a level's two views run in two threads (level.views_in_threads): each view's
        # classifier gets its own session on half the thread budget, so both never run more
        # threads than the budget
        share = max(1, (threads or sessions.cpu_budget()) // 2)
        replica = 0 if mirrored_of is None else 1
        self.session = sessions.get_session(card.fusion, share, replica) if classifier else None
        self.name = f"{card.name}/fused" + ("/int8" if precision == "int8" else "")
        self.tuned_penalties = card.sgm_penalties("fused")
        self.occlusion_similarity = card.occlusion_similarity("fused")
        self.sgm_directions = self.spec.sgm_directions
        self.source = mirrored_of  # the left view's cost, whose context images this one mirrors
        self.bytes_per_cell, self.bytes_per_pixel = strip_bytes_of(self.spec)
        self.states: SeamStore | None = None
        #: the factor on the aggregated inputs' penalties for the prepared pair (``noise_scale``)
        self.aggregation_scale = 1.0
        self.level_lo: np.ndarray | None = None
        self.level_hi: np.ndarray | None = None

    @property
    def feature_seconds(self) -> float:
        return self.learned.feature_seconds if self.learned is not None else 0.0

    def _cost(self, logits: np.ndarray) -> np.ndarray:
        """Cost of the cells: NLL_SCALE * min(-log p, NLL_CLIP), p = sigmoid(logit)."""
        nll = np.logaddexp(np.float32(0.0), -logits.astype(np.float32))
        np.minimum(nll, NLL_CLIP, out=nll)
        nll *= NLL_SCALE
        return nll

    @staticmethod
    def similarity(cost: np.ndarray) -> np.ndarray:
        """The matching probability p = exp(-cost / NLL_SCALE) (0 where the NLL was clipped)."""
        p = np.exp(-cost / NLL_SCALE)
        return np.where(cost >= NLL_SCALE * NLL_CLIP * 0.999, 0.0, p).astype(np.float32)

    def mirror(self) -> FusedCost:
        return FusedCost(self.card, self.threads, self.precision, mirrored_of=self, classifier=self.classifier)

    def prepare(self, left, right, left_valid, right_valid) -> None:
        if self.learned is not None:
            self.learned.prepare(left, right, left_valid, right_valid)
        for c in self.raw_costs:
            c.prepare(left, right, left_valid, right_valid)
        self.guide = left.astype(np.float32, copy=False)
        if self.source is None:
            wants_noise = self.spec.noise_input or self.spec.noise_adaptive
            noise = pair_noise(left, right, left_valid, right_valid) if wants_noise else None
            channel = noise if self.spec.noise_input else None
            self.context = context_features(left, channel)
            self.right_context = context_features(right, channel)
            if self.spec.noise_adaptive:  # the context's second channel is the left grey deviation
                ratio = noise_ratio(left, right, left_valid, right_valid, noise, self.context[:, :, 1])
                self.aggregation_scale = noise_scale(ratio, self.spec.noise_adaptive)
        else:  # the mirrored pair: the left view's context images, mirrored (the features are symmetric)
            self.aggregation_scale = self.source.aggregation_scale
            self.context = self.source.right_context[:, ::-1]
            self.right_context = self.source.context[:, ::-1]
        self.right_edge = self.right_context[:, :, 2]

    def _aggregated(self) -> list[tuple[int | None, Penalties]]:
        """The aggregated inputs in order: (index into the raw costs, or None for the cosine;
        their penalties)."""
        ncc = Penalties(**self.spec.penalties)
        if self.aggregation_scale != 1.0:
            ncc = ncc.scaled(self.aggregation_scale)
        todo: list[tuple[int | None, Penalties]] = [(i, ncc) for i in self.spec.aggregated]
        if self.spec.aggregate_cosine:
            todo.append((None, Penalties(**self.spec.cosine_penalties)))
        return todo

    def _directions(self) -> tuple[tuple[int, int], ...]:
        return DIRECTIONS_8 if self.spec.directions == 8 else DIRECTIONS_4

    def plan_rows(
        self,
        lo: np.ndarray,
        hi: np.ndarray,
        requests: list[slice],
        chunks: list[slice],
        budget_bytes: float,
        disk_bytes: float = 0.0,
    ) -> None:
        """Each request is computed on its rows and ``range_window // 2`` more on either side
        (the winner-range inputs read that far), and the SGM-aggregated inputs' vertical paths
        enter it with their state at the rows beyond: from one downward and one upward scan of
        those inputs over ``chunks``, here (their states in a ``SeamStore``). The downward scan
        keeps the inputs' blocks it computes for the upward one, within ``disk_bytes`` on disk;
        those that do not fit are computed again."""
        self.end_rows()
        self.level_lo, self.level_hi = lo, hi
        n = lo.shape[0]
        spans = [self._extended(r, n) for r in requests]
        down = Counter(a - 1 for a, _ in spans if a > 0)
        up = Counter(b for _, b in spans if b < n)
        self.states = SeamStore(budget_bytes)
        blocks_kept = SeamStore(0, disk_bytes)
        # each scan runs only as far as the last row whose state a request reads, and the
        # downward one keeps only the blocks the upward one reaches
        last_down = max(down, default=-1)
        last_up = min(up, default=n)
        try:
            for j, (source, pen) in enumerate(self._aggregated()):
                for step, want, order in ((1, down, chunks), (-1, up, chunks[::-1])):
                    state = None
                    for c in order:
                        if (step > 0 and c.start > last_down) or (step < 0 and c.stop <= last_up):
                            break
                        blocks = kept_blocks(blocks_kept, c, j) if step < 0 else None
                        if blocks is None:
                            blocks = self._source_blocks(source, c, lo[c], hi[c])
                            if step > 0 and c.stop > last_up:
                                keep_blocks(blocks_kept, blocks, c.start, j)
                        edge = c.stop - 1 if step > 0 else c.start
                        mine = {r for r in want if c.start <= r < c.stop}
                        got = vertical_states(
                            blocks,
                            pen,
                            self.guide,
                            self._directions(),
                            None,
                            c.start,
                            step,
                            state,
                            mine | {edge},
                            kernels=self.kernels,
                        )
                        state = got.get(edge)
                        for r in mine:
                            self.states.put((j, step, r), got[r], want[r])
        finally:
            blocks_kept.close()

    def end_rows(self) -> None:
        if self.states is not None:
            self.states.close()
        self.states = None
        self.level_lo = self.level_hi = None

    def _extended(self, rows: slice, n: int) -> tuple[int, int]:
        h = self.spec.range_window // 2
        return max(0, rows.start - h), min(n, rows.stop + h)

    def _source_blocks(self, source: int | None, rows: slice, lo: np.ndarray, hi: np.ndarray) -> list[RowBlock]:
        """An aggregated input's source costs as row blocks (NCC fills its blocks directly)."""
        if source is None:
            assert self.learned is not None  # aggregate_cosine needs the cosine (FusionSpec)
            return self.learned.blocks(rows, lo, hi)
        return self.raw_costs[source].blocks(rows, lo, hi)

    @property
    def raw_costs(self) -> list[ZeroMeanNCC | Census | BirchfieldTomasi]:
        """The raw costs in the spec's order: NCC per window, census per window, then BT."""
        return [*self.nccs, *self.censuses, *self.bts]

    def base_volumes(self, rows: slice, lo: np.ndarray, hi: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
        """The classifier's input volumes of ``rows`` in order (NCC per window, census per
        window, the aggregated ones, the cosine when the spec has it) and their common offset. The aggregated ones'
        vertical paths enter with the states ``plan_rows`` kept for these rows, else they start at
        the rows' edges.

        They are made one source at a time, so that few strip-sized arrays live at once
        (``strip_bytes_of``): each raw cost's row blocks are aggregated, then put on the
        banded layout and dropped; the cosine comes last."""
        todo = self._aggregated()
        agg: list[np.ndarray | None] = [None] * len(todo)
        vols = []
        offset, band = banded_layout(lo, hi)
        banded = compiled(self.kernels)  # the kernels write and aggregate the banded layout
        names = card_schema.fusion_experts(self.spec.as_card())
        steps, done = len(self.raw_costs) + len(todo), 0
        for i, c in enumerate(self.raw_costs):
            self.step(BASE_SHARE * done / steps, f"fused cost: {names[i]} volume")
            blocks = None if banded else c.blocks(rows, lo, hi)
            vol = c.volume(rows, lo, hi) if blocks is None else BandedVolume.from_blocks(blocks, lo, hi, self.kernels)
            done += 1
            for j, (source, pen) in enumerate(todo):
                if source == i:
                    self.step(BASE_SHARE * done / steps, f"fused cost: {names[len(self.raw_costs) + j]} aggregation")
                    agg[j] = self._aggregate(j, blocks, vol, hi, pen, rows)
                    done += 1
            vols.append(vol)
            del blocks
        cos = self.learned.volume(rows, lo, hi) if self.learned is not None else None
        for j, (source, pen) in enumerate(todo):
            if source is None:
                assert cos is not None  # aggregate_cosine needs the cosine (FusionSpec)
                agg[j] = self._aggregate(j, None, cos, hi, pen, rows)
        costs = [v.cost for v in vols] + [a for a in agg if a is not None] + ([cos.cost] if cos is not None else [])
        return costs, offset

    def _aggregate(
        self, j: int, blocks: list[RowBlock] | None, vol: BandedVolume, hi: np.ndarray, pen: Penalties, rows: slice
    ) -> np.ndarray:
        """The ``j``-th aggregated input of ``rows`` from its source's costs ``vol`` (intervals
        from its offsets to ``hi``; ``blocks``: the same costs as row blocks, or None), on
        ``vol``'s layout, divided by the number of paths."""
        n = self.guide.shape[0]
        enter = {}
        if self.states is not None:
            for step, row in ((1, rows.start - 1), (-1, rows.stop)):
                if 0 <= row < n:
                    state = self.states.pop((j, step, row))
                    if state is None:
                        raise RuntimeError(f"rows {rows.start}..{rows.stop} were not planned (plan_rows)")
                    enter[step] = state
        directions = self._directions()
        scale = 1.0 / len(directions)
        if blocks is None or banded_runs(pen, self.guide, self.kernels):
            return aggregate_banded(vol, hi, pen, self.guide, directions, rows.start, enter, scale, self.kernels)
        sums = aggregate_blocks(blocks, pen, self.guide, directions, None, rows.start, enter, kernels=self.kernels)
        a = blocks_cells([(b.r0, b.r1, b.offset, b.sums) for b in sums], vol.offset, vol.band, self.kernels)
        del sums
        a *= np.float32(scale)
        return a

    def inputs(self, rows: slice, lo: np.ndarray, hi: np.ndarray, core: slice | None = None):
        """Yield (first row, last row + 1, inputs (F, N), candidate mask, kept mask) for blocks of
        the strip ``rows`` (strip-relative rows; only those of ``core`` when given), at most about
        ``CELLS_PER_RUN`` cells each."""
        vols, offset = self.base_volumes(rows, lo, hi)
        n, w, k = vols[0].shape
        first, stop = (0, n) if core is None else (core.start, core.stop)
        self.step(BASE_SHARE, "fused cost: per-pixel statistics")
        stats = pixel_stats(vols, offset, self.spec.range_window, self.kernels, hi)
        step = max(1, CELLS_PER_RUN // max(1, w * k))
        ctx, redge = self.context[rows], self.right_edge[rows]
        spec = self.spec
        seen = self._right_winners(rows, lo, hi) if spec.cross_check else None
        for a in range(first, stop, step):
            b = min(stop, a + step)
            self.step(STATS_SHARE + (1 - STATS_SHARE) * (a - first) / max(1, stop - first), "fused cost: classifier")
            part = slice(a, b)
            x, valid, kept = cell_inputs(vols, stats, ctx, offset, redge, part, spec.prune_costs, spec.prune, seen)
            yield a - first, b - first, x, valid, kept

    def _right_winners(self, rows: slice, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """The right view's cosine winners on ``rows`` over the range of their intervals."""
        have = hi >= lo
        if not have.any():
            return np.full(lo.shape, np.nan, np.float32)
        assert self.learned is not None  # cross_check needs the cosine (FusionSpec)
        return self.learned.right_winners(rows, int(lo[have].min()), int(hi[have].max()))

    def volume(self, rows: slice, lo: np.ndarray, hi: np.ndarray) -> BandedVolume:
        """The fused costs of ``rows``; after ``plan_rows``, those one request of the whole level
        gives (the inputs are computed on the rows the winner-range window reads too)."""
        out: BandedVolume | None = None  # made after the pixel statistics, beside whose temporaries it would sit
        if self.level_lo is not None and self.level_hi is not None:
            e0, e1 = self._extended(rows, self.guide.shape[0])
            core = slice(rows.start - e0, rows.stop - e0)
            ext = slice(e0, e1)
            blocks = self.inputs(ext, self.level_lo[ext], self.level_hi[ext], core)
        else:
            blocks = self.inputs(rows, lo, hi)
        for a, b, x, valid, kept in blocks:
            if out is None:
                out = BandedVolume.from_intervals(lo, hi)
            k = out.band
            valid, kept = valid[:, :, :k], kept[:, :, :k]  # cells beyond these rows' band are no candidates
            block = out.cost[a:b]
            block[valid] = NLL_SCALE * NLL_CLIP  # pruned cells: the largest cost
            if not x.shape[1]:
                continue
            logits = sessions.run(self.session, {"inputs": x})[0].reshape(-1)
            block[kept] = self._cost(logits)
        return out if out is not None else BandedVolume.from_intervals(lo, hi)
