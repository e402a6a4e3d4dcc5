"""Birchfield and Tomasi's one-pixel cost: sampling insensitivity, a known shift, its place
among the fused cost's raw inputs."""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter, shift

from service.pipeline.matching_cost.pixelwise import BT_SCALE, BirchfieldTomasi, half_pixel_range


def _smooth(h: int, w: int, seed: int) -> np.ndarray:
    img = gaussian_filter(np.random.default_rng(seed).random((h, w)), 1.5)
    return ((img - img.min()) / np.ptp(img)).astype(np.float32)


def _volume(left, right, lo, hi):
    cost = BirchfieldTomasi()
    ok = np.ones(left.shape, bool)
    cost.prepare(left, right, ok, ok)
    return cost.volume(slice(0, left.shape[0]), np.full(left.shape, lo, np.int32), np.full(left.shape, hi, np.int32))


def test_half_pixel_range_brackets_the_interpolated_neighbours():
    img = np.array([[0.0, 1.0, 0.5, 0.5]], np.float32)
    lo, hi = half_pixel_range(img)
    np.testing.assert_allclose(lo, [[0.0, 0.5, 0.5, 0.5]])
    np.testing.assert_allclose(hi, [[0.5, 1.0, 0.75, 0.5]])


def test_bt_is_blind_to_a_half_pixel_shift_and_finds_a_whole_one():
    """On a linear ramp shifted by half a pixel the cost is 0 at d = 0 (a plain absolute
    difference is not); on a smooth texture shifted by 4 px the true disparity costs 0 and the
    others cost more on average; every value is in [0, 1] and saturates at ``BT_SCALE``."""
    ramp = np.tile(np.linspace(0.0, 1.0, 48, dtype=np.float32), (6, 1))
    half = np.tile(np.linspace(0.0, 1.0, 48, dtype=np.float32) - 0.5 / 47, (6, 1))
    vol = _volume(ramp, half, 0, 0)
    assert vol.cost[:, 2:-2, 0].max() == 0.0
    assert np.abs(ramp - half)[:, 2:-2].min() > 0
    left = _smooth(32, 96, seed=2)
    right = np.roll(left, -4, axis=1)
    vol = _volume(left, right, 0, 9)
    inner = vol.cost[:, 16:-16]
    assert inner[:, :, 4].max() == 0.0
    others = np.delete(inner, 4, axis=2)
    assert others.mean() > 0.05 and 0.0 <= vol.cost.min() and vol.cost[vol.cost < 1e3].max() <= 1.0
    flat = np.full((4, 32), 0.2, np.float32)
    assert _volume(flat, flat + 2 * BT_SCALE, 0, 0).cost[:, 1:, 0].min() == 1.0


def test_bt_is_symmetric_in_its_views():
    """Matching the mirrored pair gives the same cells (the minimum of both directions)."""
    left = _smooth(16, 64, seed=5)
    right = shift(left, (0, -3.3), order=1, mode="nearest").astype(np.float32)
    a = _volume(left, right, 2, 5).cost
    b = _volume(right[:, ::-1], left[:, ::-1], 2, 5).cost[:, ::-1]
    # cell (x, d) of the pair is cell (x - d) of the mirrored pair's left view
    for k, d in enumerate(range(2, 6)):
        np.testing.assert_allclose(a[:, 10:-10, k], b[:, 10 - d : -10 - d, k], atol=1e-6)


def test_fused_bt_inputs_come_after_the_census_ones():
    """``FusionSpec.bt`` adds one raw cost after the census (its three inputs there), recorded in
    the card's entry only when set and read back."""
    import dataclasses

    from service.inference import registry
    from service.pipeline.matching_cost.fusion.cost import FusedCost
    from service.pipeline.matching_cost.fusion.inputs import input_count
    from service.pipeline.matching_cost.fusion.spec import FusionSpec

    card = registry.get("msaff")
    left = _smooth(40, 80, seed=3)
    right = np.roll(left, -4, axis=1)
    ok = np.ones(left.shape, bool)
    lo, hi = np.full(left.shape, -3, np.int32), np.full(left.shape, 10, np.int32)
    xs = {}
    for bt in (False, True):
        spec = FusionSpec(census=(5,), bt=bt, aggregated=(0, 1), cosine=False, prune=0.2)
        assert ("bt" in spec.as_card()) == bt and spec.raw == 2 + bt
        entry = {**card.card, "fusion": spec.as_card()}
        again = FusionSpec.from_card(dataclasses.replace(card, card=entry))
        assert again.bt == bt and again.as_card() == spec.as_card()
        cost = FusedCost(card, spec=spec, classifier=False)
        cost.prepare(left, right, ok, ok)
        blocks = list(cost.inputs(slice(0, 40), lo, hi))
        xs[bt] = np.concatenate([b[2] for b in blocks], axis=1)
        assert xs[bt].shape[0] == spec.inputs == input_count(4 + bt)
    plain, with_bt = xs[False], xs[True]
    assert np.array_equal(with_bt[:6], plain[:6]) and np.array_equal(with_bt[9:], plain[6:])
    vol = _volume(left, right, -3, 10).cost
    kept = np.concatenate([b[4] for b in blocks])
    assert np.array_equal(with_bt[6], vol[kept])
