"""The vectorised SGM against a slow, obviously-correct per-pixel implementation, with each of
the kernels (the NumPy reference and the compiled numba scans)."""

import itertools
from dataclasses import replace

import numpy as np
import pytest

from service.pipeline.sgm import DIRECTIONS_8, Penalties, aggregate
from service.pipeline.volume import INVALID, BandedVolume


@pytest.fixture(autouse=True, params=["numpy", "numba"])
def kernels(request, monkeypatch):
    """Every test here runs on both kernels (``DEEPSIM_KERNELS``)."""
    monkeypatch.setenv("DEEPSIM_KERNELS", request.param)
    return request.param


def _edge_penalties(pen: Penalties, guide, other, y, x, py, px, d, direction):
    """MC-CNN's P1, P2 at one cell, by its definition."""
    w = guide.shape[1]
    d1 = abs(float(guide[y, x]) - float(guide[py, px]))
    xr, pxr = x - d, px - d
    d2 = abs(float(other[y, xr]) - float(other[py, pxr])) if 0 <= xr < w and 0 <= pxr < w else 0.0
    n = int(d1 >= pen.tau) + int(d2 >= pen.tau)
    div = (1.0, pen.q1, pen.q1 * pen.q2)[n]
    p1 = pen.p1 / div / (pen.vertical if direction[1] == 0 else 1.0)
    return p1, pen.p2 / div


def reference_path(cost, offset, direction, pen: Penalties, guide=None, other=None):
    """L_r by the textbook recurrence, one pixel and one disparity at a time (float64)."""
    h, w, k = cost.shape
    dy, dx = direction
    out = np.zeros((h, w, k))
    ys = range(h) if dy >= 0 else range(h - 1, -1, -1)
    xs = range(w) if dx >= 0 else range(w - 1, -1, -1)
    order = [(y, x) for y in ys for x in xs] if dy != 0 else [(y, x) for x in xs for y in range(h)]
    for y, x in order:
        py, px = y - dy, x - dx
        if not (0 <= py < h and 0 <= px < w):
            out[y, x] = cost[y, x]
            continue
        prev = {int(offset[py, px]) + j: out[py, px, j] for j in range(k)}
        m = min(prev.values())
        p2 = pen.p2
        if pen.adaptive:
            grad = abs(float(guide[y, x]) - float(guide[py, px]))
            p2 = max(pen.p1, pen.alpha / (grad + pen.beta) + pen.gamma)
        for j in range(k):
            d = int(offset[y, x]) + j
            p1 = pen.p1
            if pen.edges:
                p1, p2 = _edge_penalties(pen, guide, other, y, x, py, px, d, direction)
            best = min(
                prev.get(d, np.inf),
                prev.get(d - 1, np.inf) + p1,
                prev.get(d + 1, np.inf) + p1,
                m + p2,
            )
            # (best - m) first: after a pixel without candidates both are 1e30
            out[y, x, j] = cost[y, x, j] + (best - m)
    return out


def random_volume(rng, h=6, w=7, k=4, banded=True, invalid=0.1):
    cost = rng.random((h, w, k)).astype(np.float32)
    cost[rng.random((h, w, k)) < invalid] = INVALID
    offset = rng.integers(-2, 3, (h, w)).astype(np.int32) if banded else np.zeros((h, w), np.int32)
    return BandedVolume(cost, offset)


@pytest.mark.parametrize("direction", DIRECTIONS_8)
@pytest.mark.parametrize("banded", [False, True])
def test_each_direction_matches_reference(direction, banded):
    rng = np.random.default_rng(hash((direction, banded)) % 2**32)
    vol = random_volume(rng, banded=banded)
    pen = Penalties(p1=0.15, p2=0.6)
    ours = aggregate(vol, pen, directions=(direction,))
    ref = reference_path(vol.cost.astype(np.float64), vol.offset, direction, pen)
    valid = vol.cost < 1e29
    np.testing.assert_allclose(ours[valid], ref[valid], rtol=1e-5, atol=1e-5)
    assert (ours[~valid] >= 1e29).all()


def test_adaptive_p2_matches_reference():
    rng = np.random.default_rng(7)
    vol = random_volume(rng, h=5, w=8, k=5)
    guide = rng.random((5, 8)).astype(np.float32)
    pen = Penalties(p1=0.1, p2=0.5, adaptive=True, alpha=0.05, beta=0.1, gamma=0.2)
    for direction in DIRECTIONS_8:
        ours = aggregate(vol, pen, guide=guide, directions=(direction,))
        ref = reference_path(vol.cost.astype(np.float64), vol.offset, direction, pen, guide)
        valid = vol.cost < 1e29
        np.testing.assert_allclose(ours[valid], ref[valid], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("banded", [False, True])
def test_two_image_edge_penalties_match_reference(banded):
    rng = np.random.default_rng(11 + banded)
    vol = random_volume(rng, h=6, w=9, k=5, banded=banded)
    guide = rng.random((6, 9)).astype(np.float32)
    other = rng.random((6, 9)).astype(np.float32)
    pen = Penalties.two_image_edges(p1=0.2, p2=0.9, tau=0.4, q1=3.0, q2=2.0, vertical=1.5)
    for direction in DIRECTIONS_8:
        ours = aggregate(vol, pen, guide=guide, directions=(direction,), other=other)
        ref = reference_path(vol.cost.astype(np.float64), vol.offset, direction, pen, guide, other)
        valid = vol.cost < 1e29
        np.testing.assert_allclose(ours[valid], ref[valid], rtol=1e-5, atol=1e-5, err_msg=str(direction))
    # flat images: the plain penalties
    flat = np.zeros((6, 9), np.float32)
    plain = aggregate(vol, Penalties(p1=0.2, p2=0.9), directions=DIRECTIONS_8)
    same = aggregate(vol, replace(pen, vertical=1.0), guide=flat, directions=DIRECTIONS_8, other=flat)
    np.testing.assert_allclose(same, plain, rtol=1e-6)
    with pytest.raises(ValueError, match="other image"):
        aggregate(vol, pen, guide=guide)
    with pytest.raises(ValueError, match="not both"):
        Penalties(adaptive=True, edges=True)


def test_edge_adaptive_penalties_have_the_documented_shape():
    from service.pipeline.config import NCC_PENALTIES

    pen = Penalties.edge_adaptive(p1=0.4, p2=2.0, beta=0.05, floor=0.2)
    flat = pen.alpha / (0.0 + pen.beta) + pen.gamma
    edge = pen.alpha / (1.0 + pen.beta) + pen.gamma
    assert flat == pytest.approx(1.2 * 2.0) and edge == pytest.approx(2.0 * (0.05 / 1.05 + 0.2))
    assert pen.alpha / (pen.beta + pen.beta) + pen.gamma == pytest.approx(0.5 * 2.0 + 0.2 * 2.0)
    # rescaling keeps the shape; the NCC penalties are the shape beta 0.1, floor 0.3
    assert pen.with_p2(4.0) == Penalties.edge_adaptive(p1=0.4, p2=4.0, beta=0.05, floor=0.2)
    assert NCC_PENALTIES == Penalties(p1=0.4, p2=1.0, adaptive=True, alpha=0.1, beta=0.1, gamma=0.3)


def test_eight_paths_sum_the_single_paths():
    rng = np.random.default_rng(3)
    vol = random_volume(rng, h=9, w=11, k=6)
    pen = Penalties()
    total = aggregate(vol, pen)
    parts = sum(aggregate(vol, pen, directions=(d,)).astype(np.float64) for d in DIRECTIONS_8)
    valid = vol.cost < 1e29
    np.testing.assert_allclose(total[valid], parts[valid], rtol=1e-5)


def test_dense_volume_equals_banded_volume_with_same_cells():
    """A dense volume and the same cells stored with per-pixel offsets give the same sums."""
    rng = np.random.default_rng(5)
    h, w, dmin, dmax = 7, 9, -3, 4
    dense = rng.random((h, w, dmax - dmin + 1)).astype(np.float32)
    ours_dense = aggregate(BandedVolume(dense, np.full((h, w), dmin, np.int32)))
    # the same cells with a per-pixel offset and INVALID padding beyond the range
    offset = rng.integers(dmin - 2, dmin + 1, (h, w)).astype(np.int32)
    k = dmax - dmin + 1 + 2
    banded = np.full((h, w, k), INVALID, np.float32)
    for y, x in itertools.product(range(h), range(w)):
        for j in range(k):
            d = offset[y, x] + j
            if dmin <= d <= dmax:
                banded[y, x, j] = dense[y, x, d - dmin]
    ours_banded = aggregate(BandedVolume(banded, offset))
    for y, x in itertools.product(range(h), range(w)):
        for j in range(k):
            d = offset[y, x] + j
            if dmin <= d <= dmax:
                assert ours_banded[y, x, j] == pytest.approx(ours_dense[y, x, d - dmin], rel=1e-5)


def ragged_volume(rng, h=37, w=9, k=6):
    """Rows of several SGM blocks whose intervals drift and narrow from block to block (some
    pixels without any candidate), as coarse-to-fine intervals do."""
    cost = rng.random((h, w, k)).astype(np.float32)
    width = rng.integers(0, k + 1, (h, w))
    width[h // 2 :] = np.minimum(width[h // 2 :], 2)  # narrow bands in the lower blocks
    cost[np.arange(k)[None, None, :] >= width[:, :, None]] = INVALID
    drift = (np.arange(h) // 5)[:, None] * 2 - 6
    offset = (drift + rng.integers(-2, 3, (h, w))).astype(np.int32)
    return BandedVolume(cost, offset)


@pytest.mark.parametrize("form", ["plain", "adaptive", "edges"])
def test_paths_cross_blocks_of_other_bands_as_the_reference(form):
    """More rows than one SGM block (``ROW_BLOCK``), each block on its own band: the paths carry
    their state from band to band exactly as the per-pixel recurrence does."""
    from service.pipeline.volume import ROW_BLOCK

    rng = np.random.default_rng({"plain": 21, "adaptive": 22, "edges": 23}[form])
    vol = ragged_volume(rng)
    assert vol.shape[0] > 2 * ROW_BLOCK
    guide = rng.random(vol.shape[:2]).astype(np.float32)
    other = rng.random(vol.shape[:2]).astype(np.float32)
    pen = {
        "plain": Penalties(p1=0.15, p2=0.6),
        "adaptive": Penalties(p1=0.1, p2=0.5, adaptive=True, alpha=0.05, beta=0.1, gamma=0.2),
        "edges": Penalties.two_image_edges(p1=0.2, p2=0.9, tau=0.4, q1=3.0, q2=2.0, vertical=1.5),
    }[form]
    valid = vol.cost < 1e29
    for direction in DIRECTIONS_8:
        ours = aggregate(vol, pen, guide=guide, directions=(direction,), other=other if form == "edges" else None)
        ref = reference_path(vol.cost.astype(np.float64), vol.offset, direction, pen, guide, other)
        np.testing.assert_allclose(ours[valid], ref[valid], rtol=1e-5, atol=1e-5, err_msg=str(direction))
        assert (ours[~valid] >= 1e29).all()


@pytest.mark.parametrize("form", ["plain", "adaptive", "edges"])
def test_strips_with_carried_states_sum_exactly_as_one_pass(form):
    """A level cut into row strips: the upward scan run first from the bottom (``vertical_states``)
    gives each strip the state its upward paths enter with, the downward state is kept from the
    strip above; the sums are bit for bit those of one pass over the whole level."""
    from service.pipeline.sgm import aggregate_blocks, vertical_states
    from service.pipeline.volume import ROW_BLOCK, to_blocks

    rng = np.random.default_rng({"plain": 31, "adaptive": 32, "edges": 33}[form])
    vol = ragged_volume(rng, h=5 * ROW_BLOCK + 7, w=11)
    h = vol.shape[0]
    guide = rng.random(vol.shape[:2]).astype(np.float32)
    other = rng.random(vol.shape[:2]).astype(np.float32) if form == "edges" else None
    pen = {
        "plain": Penalties(p1=0.15, p2=0.6),
        "adaptive": Penalties(p1=0.1, p2=0.5, adaptive=True, alpha=0.05, beta=0.1, gamma=0.2),
        "edges": Penalties.two_image_edges(p1=0.2, p2=0.9, tau=0.4, q1=3.0, q2=2.0, vertical=1.5),
    }[form]
    whole = aggregate_blocks(to_blocks(vol), pen, guide, DIRECTIONS_8, other)
    # strips with overlapping margins, as the matcher cuts them: (e0, e1) on whole blocks
    strips = [(0, 3 * ROW_BLOCK), (ROW_BLOCK, 4 * ROW_BLOCK), (3 * ROW_BLOCK, h)]
    cores = [(0, 2 * ROW_BLOCK), (2 * ROW_BLOCK, 3 * ROW_BLOCK), (3 * ROW_BLOCK, h)]

    def piece(a, b):
        return to_blocks(BandedVolume(vol.cost[a:b], vol.offset[a:b]))

    up: dict = {}
    state = None
    for a, b in cores[::-1]:
        want = {e1 for _, e1 in strips if a <= e1 < b} | {a}
        got = vertical_states(piece(a, b), pen, guide, DIRECTIONS_8, other, a, -1, state, want)
        state = got[a]
        up.update(got)
    down = None
    for s, (e0, e1) in enumerate(strips):
        enter = {k: v for k, v in ((1, down), (-1, up.get(e1))) if v is not None}
        keep = {1: {strips[s + 1][0] - 1}} if s + 1 < len(strips) else {}
        kept: dict = {}
        sums = aggregate_blocks(piece(e0, e1), pen, guide, DIRECTIONS_8, other, e0, enter, keep, kept)
        if s + 1 < len(strips):
            down = kept[(1, strips[s + 1][0] - 1)]
        for part in sums:
            ref = whole[(e0 + part.r0) // ROW_BLOCK]
            assert ref.r0 == e0 + part.r0 and ref.offset == part.offset
            np.testing.assert_array_equal(part.sums, ref.sums)
