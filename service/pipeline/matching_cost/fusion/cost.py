"""The fused cost: the base costs of a ``FusionSpec``, their inputs, and the model's classifier
over them, as one ``MatchingCost`` (the package's docstring says what it computes)."""

from __future__ import annotations

from collections import Counter

import numpy as np

from service.inference import card as card_schema
from service.inference import sessions
from service.inference.registry import ModelCard, ModelError, no_feature_graph
from service.pipeline.kernels import compiled
from service.pipeline.matching_cost.base import MatchingCost
from service.pipeline.matching_cost.census import Census
from service.pipeline.matching_cost.fusion.inputs import cell_inputs, context_features, pixel_stats
from service.pipeline.matching_cost.fusion.spec import FusionSpec
from service.pipeline.matching_cost.learned import LearnedCost
from service.pipeline.matching_cost.ncc import ZeroMeanNCC
from service.pipeline.matching_cost.pixelwise import BirchfieldTomasi
from service.pipeline.memory import fusion_strip_bytes
from service.pipeline.noise import noise_ratio, noise_scale, pair_noise
from service.pipeline.seams import SpillStore, keep_blocks, kept_blocks
from service.pipeline.sgm import (
    Penalties,
    VerticalScan,
    aggregate_banded,
    aggregate_blocks,
    banded_runs,
)
from service.pipeline.sgm import paths as sgm_paths
from service.pipeline.volume import BandedVolume, RowBlock, banded_layout, blocks_cells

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
        self.bytes_per_cell, self.bytes_per_pixel = fusion_strip_bytes(self.spec)
        self.states: SpillStore | None = None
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
        return sgm_paths(self.spec.directions)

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
        those inputs over ``chunks``, here (their states in a ``SpillStore``). The downward scan
        keeps the inputs' blocks it computes for the upward one, within ``disk_bytes`` on disk;
        those that do not fit are computed again."""
        self.end_rows()
        self.level_lo, self.level_hi = lo, hi
        n = lo.shape[0]
        spans = [self._extended(r, n) for r in requests]
        down = Counter(a - 1 for a, _ in spans if a > 0)
        up = Counter(b for _, b in spans if b < n)
        self.states = SpillStore(budget_bytes)
        blocks_kept = SpillStore(0, disk_bytes)
        # each scan runs only as far as the last row whose state a request reads, and the
        # downward one keeps only the blocks the upward one reaches
        last_down = max(down, default=-1)
        last_up = min(up, default=n)
        try:
            for j, (source, pen) in enumerate(self._aggregated()):
                for step, want, order in ((1, down, chunks), (-1, up, chunks[::-1])):
                    scan = VerticalScan(pen, self.guide, self._directions(), step, kernels=self.kernels)
                    for c in order:
                        if (step > 0 and c.start > last_down) or (step < 0 and c.stop <= last_up):
                            break
                        blocks = kept_blocks(blocks_kept, c, j) if step < 0 else None
                        if blocks is None:
                            blocks = self._source_blocks(source, c, lo[c], hi[c])
                            if step > 0 and c.stop > last_up:
                                keep_blocks(blocks_kept, blocks, c.start, j)
                        for r, state in scan.advance(blocks, c, set(want)).items():
                            self.states.put((j, step, r), state, want[r])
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
        (``memory.fusion_strip_bytes``): each raw cost's row blocks are aggregated, then put on the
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
