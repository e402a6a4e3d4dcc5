"""Semi-global matching (Hirschmueller 2008) on banded volumes with per-pixel offsets.

For each path direction r, L_r(p, d) = C(p, d) + min(L_r(p-r, d), L_r(p-r, d +- 1) + P1,
min_k L_r(p-r, k) + P2) - min_k L_r(p-r, k), where L_r(p-r, d) is +infinity when d is
outside the band of p-r and a path starts (L_r = C) at the image border. The result is
the sum of L_r over the directions, a volume with the same offsets as the input.

The scan is vectorised over whole rows (or columns): one Python step per row, with the
paths that share a scan order (the three downward ones, the three upward ones, then
left-to-right and right-to-left) stacked and advanced together.

The work is done on row blocks (``volume.RowBlock``), each on its own band: the downward and
upward paths carry their state from block to block, the horizontal ones run on groups of whole
blocks. The sums are those of the per-pixel recurrence: a cell outside every pixel's interval
never takes part in a path's minimum. A row's cells are laid out (K, n1), disparity-major, so
that every operation, the minimum over the band included, runs along long rows of pixels.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from service.pipeline.sgm_scan import (
    BlockSums,
    ColumnSlabs,
    OtherEdges,
    PathState,
    RowSlabs,
    dense_offset,
    row_groups,
    scan,
    vertical_edges,
)
from service.pipeline.volume import (
    INVALID,
    INVALID_THRESHOLD,
    ROW_BLOCK,
    BandedVolume,
    RowBlock,
    blocks_cells,
    to_blocks,
)

#: (dy, dx) of the previous pixel relative to the current one is (-dy, -dx).
DIRECTIONS_8 = ((0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1))
DIRECTIONS_4 = ((0, 1), (0, -1), (1, 0), (-1, 0))


def paths(count: int) -> tuple[tuple[int, int], ...]:
    """The path directions of an SGM over ``count`` paths (8 or 4)."""
    assert count in (4, 8), count
    return DIRECTIONS_8 if count == 8 else DIRECTIONS_4


@dataclass(frozen=True)
class Penalties:
    """SGM penalties, in cost units.

    ``p2`` is the fixed penalty for jumps over one disparity; with ``adaptive`` it becomes
    Pandora's inverse gradient form ``alpha / (|I(p) - I(p-r)| + beta) + gamma`` on the
    guide image's grey values (0..1 after normalisation), never below ``p1``.

    With ``edges`` (MC-CNN's form, Zbontar and LeCun 2016) both penalties depend on both images,
    per pixel and disparity: with D1 = |I(p) - I(p-r)| on the guide and D2 = |J(p-d) - J(p-r-d)|
    on the other image (``aggregate``'s ``other``), P1 and P2 are divided by ``q1`` where one of
    D1, D2 reaches ``tau`` and by ``q1 * q2`` where both do; P1 is further divided by
    ``vertical`` on the vertical paths. Exclusive with ``adaptive``.
    """

    p1: float = 0.1
    p2: float = 0.5
    adaptive: bool = False
    alpha: float = 0.05
    beta: float = 0.1
    gamma: float = 0.2
    edges: bool = False
    tau: float = 0.05
    q1: float = 2.0
    q2: float = 2.0
    vertical: float = 1.0

    def __post_init__(self) -> None:
        if self.adaptive and self.edges:
            raise ValueError("SGM penalties are either adaptive (left image) or edges (both images), not both")
        if self.edges and (self.q1 < 1 or self.q2 < 1 or self.vertical < 1 or self.tau < 0):
            raise ValueError("edge penalties need q1, q2, vertical >= 1 and tau >= 0")

    @classmethod
    def two_image_edges(
        cls, p1: float, p2: float, tau: float = 0.05, q1: float = 2.0, q2: float = 2.0, vertical: float = 1.0
    ) -> Penalties:
        """MC-CNN's penalties: ``p1``, ``p2`` in flat areas, divided across grey steps of at
        least ``tau`` in one image (``q1``) or both (``q1 * q2``)."""
        return cls(p1=p1, p2=p2, edges=True, tau=tau, q1=q1, q2=q2, vertical=vertical)

    @classmethod
    def edge_adaptive(cls, p1: float, p2: float, beta: float = 0.1, floor: float = 0.3) -> Penalties:
        """Adaptive P2 of scale ``p2``: ``p2 * beta / (|dI| + beta) + floor * p2``, so P2 is
        ``(1 + floor) p2`` in flat areas and falls towards ``floor * p2`` across edges; a smaller
        ``beta`` makes the fall sharper (grey steps of about ``beta`` already halve it)."""
        return cls(p1=p1, p2=p2, adaptive=True, alpha=round(p2 * beta, 9), beta=beta, gamma=round(floor * p2, 9))

    def with_p2(self, p2: float) -> Penalties:
        """These penalties at P2 scale ``p2``: the adaptive form's alpha and gamma scale with it,
        so its edge shape (beta, alpha / p2, gamma / p2) is kept."""
        k = p2 / self.p2 if self.p2 else 1.0
        return replace(self, p2=p2, alpha=round(self.alpha * k, 9), gamma=round(self.gamma * k, 9))

    def scaled(self, k: float) -> Penalties:
        """These penalties with P1 and P2 times ``k`` (``with_p2``: the edge shape kept)."""
        return replace(self.with_p2(round(self.p2 * k, 9)), p1=round(self.p1 * k, 9))


def _scan_groups(directions: tuple[tuple[int, int], ...]):
    """Group directions by scan order: (transposed, step, [secondary shifts])."""
    groups: dict[tuple[bool, int], list[int]] = {}
    for dy, dx in directions:
        if dy == 0:
            key, shift = (True, dx), 0
        else:
            key, shift = (False, dy), dx
        groups.setdefault(key, []).append(shift)
    return [(t, s, shifts) for (t, s), shifts in groups.items()]


def aggregate(
    volume: BandedVolume,
    penalties: Penalties = Penalties(),
    guide: np.ndarray | None = None,
    directions: tuple[tuple[int, int], ...] = DIRECTIONS_8,
    other: np.ndarray | None = None,
    kernels: str | None = None,
) -> np.ndarray:
    """Sum of the SGM path costs over ``directions``: float32 (H, W, K), same offsets.

    ``guide`` is the left grey image (H, W), float32 in 0..1, required when the
    penalties are adaptive or ``edges``; ``other`` is the right image in the same frame
    (pixel (y, x) at disparity d sees other[y, x - d]), required with ``edges``; ``kernels``
    as ``aggregate_blocks`` takes it.
    """
    blocks = to_blocks(volume, kernels=kernels)
    return sums_volume(aggregate_blocks(blocks, penalties, guide, directions, other, kernels=kernels), volume, kernels)


def sums_volume(sums: list[BlockSums], like: BandedVolume, kernels: str | None = None) -> np.ndarray:
    """Row blocks' sums back on the cells of the banded volume ``like``: (H, W, K) float32,
    INVALID where a cell lies outside its block's band (``kernels``: ``volume.blocks_cells``')."""
    return blocks_cells([(b.r0, b.r1, b.offset, b.sums) for b in sums], like.offset, like.band, kernels)


def aggregate_blocks(
    blocks: list[RowBlock],
    penalties: Penalties = Penalties(),
    guide: np.ndarray | None = None,
    directions: tuple[tuple[int, int], ...] = DIRECTIONS_8,
    other: np.ndarray | None = None,
    row0: int = 0,
    enter: dict[int, PathState] | None = None,
    keep: dict[int, set[int]] | None = None,
    kept: dict[tuple[int, int], PathState] | None = None,
    kernels: str | None = None,
) -> list[BlockSums]:
    """``aggregate`` on row blocks (consecutive, from row 0): the SGM sums of each block, on its
    band; ``guide`` and ``other`` (H, W) as ``aggregate`` takes them.

    Row strips of a level: the blocks are image rows ``row0 + r``; ``guide`` and ``other`` then
    hold the whole level (the penalties of a strip's first row read the row before it).
    ``enter[step]`` is the state of the vertical scan ``step`` (+1 downward, -1 upward) at the
    image row before the first one it reaches here; ``keep[step]`` names image rows whose state
    goes into ``kept[(step, row)]``. With both, a level cut into strips gets the sums of one
    pass over it. ``kernels``: numpy (this module, the reference) or numba
    (``service.pipeline.kernels``: the same sums); None: ``kernels.resolve``'s default."""
    if (penalties.adaptive or penalties.edges) and guide is None:
        raise ValueError("adaptive or edge penalties need the guide image")
    if penalties.edges and (other is None or other.shape != guide.shape):  # type: ignore[union-attr]
        raise ValueError("edge penalties need the other image, shaped as the guide")
    if _compiled(kernels, guide, other if penalties.edges else None):
        from service.pipeline.kernels import sgm as compiled

        sums, got = compiled.aggregate_blocks(
            blocks, penalties, guide, other, row0, _scan_groups(directions), enter, keep
        )
        if kept is not None:
            kept.update({key: PathState(v, o) for key, (v, o) in got.items()})
        return [BlockSums(rb.r0, rb.r1, rb.offset, s) for rb, s in zip(blocks, sums)]
    n1 = blocks[0].cost.shape[2]
    pairs = [(BlockSums(rb.r0, rb.r1, rb.offset, np.zeros_like(rb.cost)), rb.cost) for rb in blocks]
    edges_on = other is not None and penalties.edges
    scans = _scan_groups(directions)
    horizontal = [(step, shifts) for t, step, shifts in scans if t]
    for step, shifts in [(step, shifts) for t, step, shifts in scans if not t]:
        slabs = [RowSlabs(row0 + b.r0, row0 + b.r1, b.offset, c, b.sums) for b, c in pairs]
        state = (enter or {}).get(step)
        rows = (keep or {}).get(step, set())
        edges = vertical_edges(pairs, other, row0, step, penalties)
        got = scan(slabs, guide, step, shifts, penalties, edges, state, rows)
        if kept is not None:
            kept.update({(step, r): v for r, v in got.items()})
    if horizontal:
        # horizontal paths: each row keeps its block's band along the whole path; groups of whole
        # blocks, on the widest band of each group, copied for both directions one group at a time,
        # each group at most half the cells (its two copies at most the blocks' own memory)
        widths = np.repeat([c.shape[1] for _, c in pairs], [b.r1 - b.r0 for b, _ in pairs])
        cap = max(int(widths.max()) * ROW_BLOCK, int(widths.sum()) // 2)
        for g0, g1, kg in row_groups(widths, n1, cap):
            slab = ColumnSlabs([(b, c) for b, c in pairs if g0 <= b.r0 < g1], g0, g1, kg, n1)
            o = np.ascontiguousarray(dense_offset(pairs, 0, n1)[g0:g1].T)
            g = np.ascontiguousarray(guide[row0 + g0 : row0 + g1].T) if guide is not None else None
            j = np.ascontiguousarray(other[row0 + g0 : row0 + g1].T) if other is not None else None
            for step, shifts in horizontal:

                def edges_t(kb: int, j=j, o=o, step=step) -> OtherEdges | None:
                    return OtherEdges(j, o, kb, step, True, penalties.tau) if edges_on else None

                scan([slab], g, step, shifts, penalties, edges_t)
            slab.add_to_blocks()
    for b, c in pairs:
        b.sums[c >= INVALID_THRESHOLD] = INVALID  # non-candidates stay INVALID whatever paths added
    return [b for b, _ in pairs]


def aggregate_banded(
    volume: BandedVolume,
    hi: np.ndarray,
    penalties: Penalties,
    guide: np.ndarray | None,
    directions: tuple[tuple[int, int], ...] = DIRECTIONS_8,
    row0: int = 0,
    enter: dict[int, PathState] | None = None,
    scale: float = 1.0,
    kernels: str | None = None,
) -> np.ndarray:
    """``aggregate_blocks`` on a banded volume whose pixels' intervals end at ``hi`` (start at
    its offsets), its sums on the same layout times ``scale``: (H, W, K) float32, ``INVALID *
    scale`` where no candidate is. Rows are image rows ``row0 + r``; ``enter`` as
    ``aggregate_blocks`` takes it. With the compiled kernels and constant or adaptive penalties,
    the paths run on each pixel's interval (``kernels.banded``); else on row blocks. The same
    sums either way (cells beyond a pixel's interval must be ``INVALID``)."""
    if (penalties.adaptive or penalties.edges) and guide is None:
        raise ValueError("adaptive or edge penalties need the guide image")
    if banded_runs(penalties, guide, kernels):
        from service.pipeline.kernels import banded

        return banded.aggregate(volume, hi, penalties, guide, row0, _scan_groups(directions), enter, scale)
    blocks = to_blocks(volume, kernels=kernels)
    sums = aggregate_blocks(blocks, penalties, guide, directions, None, row0, enter, kernels=kernels)
    out = sums_volume(sums, volume, kernels)
    out *= np.float32(scale)
    return out


def banded_runs(penalties: Penalties, guide: np.ndarray | None, kernels: str | None = None) -> bool:
    """Whether ``aggregate_banded`` runs each pixel's interval (compiled kernels, no edge
    penalties, a float32 guide or none) rather than row blocks."""
    return not penalties.edges and _compiled(kernels, guide, None)


def vertical_states(
    blocks: list[RowBlock],
    penalties: Penalties,
    guide: np.ndarray | None,
    directions: tuple[tuple[int, int], ...],
    other: np.ndarray | None,
    row0: int,
    step: int,
    enter: PathState | None,
    keep: set[int],
    kernels: str | None = None,
) -> dict[int, PathState]:
    """Only the vertical scan ``step`` of ``aggregate_blocks`` over ``blocks`` (image rows
    ``row0 + r``), entering with ``enter``: its state at the image rows ``keep``, no sums. A
    matcher that cuts a level into strips runs the upward scan first, strip by strip from the
    bottom, to know the state each strip's upward paths enter with."""
    shifts = next((sh for t, st, sh in _scan_groups(directions) if not t and st == step), None)
    if shifts is None:
        return {}
    if _compiled(kernels, guide, other if penalties.edges else None):
        from service.pipeline.kernels import sgm as compiled

        got = compiled.vertical_states(blocks, penalties, guide, other, row0, step, shifts, enter, keep)
        return {r: PathState(v, o) for r, (v, o) in got.items()}
    pairs = [(BlockSums(rb.r0, rb.r1, rb.offset, np.empty((0, 0, 0), np.float32)), rb.cost) for rb in blocks]
    slabs = [RowSlabs(row0 + b.r0, row0 + b.r1, b.offset, c, None) for b, c in pairs]
    edges = vertical_edges(pairs, other, row0, step, penalties)
    return scan(slabs, guide, step, shifts, penalties, edges, enter, keep)


@dataclass
class VerticalScan:
    """One vertical pass of SGM's paths over consecutive chunks of rows, ``step`` 1 (downward:
    the chunks top first) or -1 (upward: bottom first), the way a level cut into strips learns
    the state its strips' paths enter with: each chunk's paths enter with the state the chunk
    before left at its edge row, and ``advance`` gives the states at the rows asked for. The
    matcher's upward pass (``level.upward_states``) and the fused cost's aggregated inputs
    (``FusedCost.plan_rows``) both run it."""

    penalties: Penalties
    guide: np.ndarray | None
    directions: tuple[tuple[int, int], ...]
    step: int
    other: np.ndarray | None = None
    kernels: str | None = None
    state: PathState | None = None

    def advance(self, blocks: list[RowBlock], rows: slice, want: set[int]) -> dict[int, PathState]:
        """Scan the chunk ``rows`` (image rows; ``blocks``: its costs, block rows from 0); the
        states at the rows of ``want`` inside it, by row."""
        edge = rows.stop - 1 if self.step > 0 else rows.start
        mine = {r for r in want if rows.start <= r < rows.stop}
        got = vertical_states(
            blocks,
            self.penalties,
            self.guide,
            self.directions,
            self.other,
            rows.start,
            self.step,
            self.state,
            mine | {edge},
            self.kernels,
        )
        self.state = got.get(edge)
        return {r: got[r] for r in mine}


def _compiled(kernels: str | None, guide: np.ndarray | None, other: np.ndarray | None) -> bool:
    """Whether the compiled scans run: numba chosen (``kernels.resolve``) and the images float32."""
    from service.pipeline.kernels import compiled

    if not compiled(kernels):
        return False
    from service.pipeline.kernels.sgm import runs

    return runs(guide, other)
