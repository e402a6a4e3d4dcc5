"""Census cost: codes against a per-pixel reference, invariance to tone changes, a known shift,
and the census inputs of the fused cost."""

from __future__ import annotations

import numpy as np
import pytest

from service.pipeline.matching_cost.census import Census
from service.pipeline.volume import INVALID


def _texture(h: int, w: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.random((h, w)).astype(np.float32)


def _reference_codes(image: np.ndarray, window: int) -> np.ndarray:
    """One bit per other pixel of the window (row-major), set where it is darker than the
    centre; symmetric borders; in Python loops."""
    h, w = image.shape
    half = window // 2
    pad = np.pad(image, half, mode="symmetric")
    out = np.zeros((h, w), np.uint64)
    for y in range(h):
        for x in range(w):
            code, bit = 0, 0
            for dy in range(window):
                for dx in range(window):
                    if dy == half and dx == half:
                        continue
                    if pad[y + dy, x + dx] < pad[y + half, x + half]:
                        code |= 1 << bit
                    bit += 1
            out[y, x] = code
    return out


@pytest.mark.parametrize("window", [3, 5, 7])
def test_census_codes_match_a_per_pixel_reference(window):
    img = _texture(11, 13, seed=window)
    c = Census(window)
    # a strip in the middle reads rows beyond it through the symmetric border like the whole image
    assert np.array_equal(c.codes(img, 0, 11), _reference_codes(img, window))
    assert np.array_equal(c.codes(img, 4, 9), _reference_codes(img, window)[4:9])


def test_census_cost_recovers_a_shift_and_ignores_tone_curves():
    left = _texture(40, 64, seed=1)
    right = np.roll(left, -5, axis=1)
    ok = np.ones(left.shape, bool)
    lo, hi = np.full(left.shape, 0, np.int32), np.full(left.shape, 9, np.int32)
    c = Census(5)
    c.prepare(left, right, ok, ok)
    vol = c.volume(slice(0, 40), lo, hi)
    inner = (slice(2, 38), slice(14, 58))
    # the true shift costs nothing; another shift ties only where both codes are empty (a
    # pixel darkest in its window) or alike by chance
    assert (vol.cost[inner][:, :, 5] == 0).all()
    assert (np.argmin(vol.cost, axis=2)[inner] == 5).mean() > 0.95
    valid = vol.cost < INVALID
    assert ((vol.cost[valid] >= 0) & (vol.cost[valid] <= 1)).all() and not valid[
        :, :4, 5
    ].any()  # x - d outside the right image
    # a monotonic tone change of one view (gamma, gain, offset) leaves every cost as it was
    c2 = Census(5)
    c2.prepare(left, 0.2 + 0.5 * right**2.2, ok, ok)
    assert np.array_equal(c2.volume(slice(0, 40), lo, hi).cost, vol.cost)


def test_census_strips_and_nodata():
    """Strips give the rows of one whole pass; a nodata pixel on either side is no candidate."""
    left = _texture(48, 50, seed=2)
    right = np.roll(left, -3, axis=1)
    ok_l = np.ones(left.shape, bool)
    ok_r = ok_l.copy()
    ok_r[20, 30] = False
    lo, hi = np.full(left.shape, -2, np.int32), np.full(left.shape, 6, np.int32)
    c = Census(7)
    c.prepare(left, right, ok_l, ok_r)
    whole = c.volume(slice(0, 48), lo, hi).cost
    parts = [c.volume(slice(a, a + 16), lo[a : a + 16], hi[a : a + 16]).cost for a in (0, 16, 32)]
    assert np.array_equal(np.concatenate(parts), whole)
    # left (20, 33) at d = 3 reads right (20, 30)
    assert whole[20, 33, 3 + 2] == INVALID and whole[20, 34, 4 + 2] == INVALID
    assert whole[20, 33, 2 + 2] <= 1.0


def test_census_near_nodata_ignores_the_values_under_it():
    """Where a window reaches nodata, the distance counts the bits valid in both windows only:
    whatever the nodata pixels hold, the costs are the same, and they equal a per-cell count."""
    left = _texture(30, 40, seed=5)
    right = np.roll(left, -2, axis=1)
    ok_l = np.ones(left.shape, bool)
    ok_l[10:14, 18:21] = False
    ok_r = np.ones(left.shape, bool)
    ok_r[20:, 5:8] = False
    lo, hi = np.full(left.shape, 0, np.int32), np.full(left.shape, 4, np.int32)
    vols = []
    for fill in (0.0, 1.0, np.nan):
        c = Census(5)
        c.prepare(np.where(ok_l, left, fill), np.where(ok_r, right, fill), ok_l, ok_r)
        vols.append(c.volume(slice(0, 30), lo, hi).cost)
    assert np.array_equal(vols[0], vols[1]) and np.array_equal(vols[0], vols[2])
    # left (12, 22) at d = 2: its window reaches the left hole; count over the bits valid in both
    y, x, d = 12, 22, 2
    bits = [(dy, dx) for dy in range(-2, 3) for dx in range(-2, 3) if (dy, dx) != (0, 0)]
    both = [(dy, dx) for dy, dx in bits if ok_l[y + dy, x + dx] and ok_r[y + dy, x - d + dx]]
    differ = sum(
        (left[y + dy, x + dx] < left[y, x]) != (right[y + dy, x - d + dx] < right[y, x - d]) for dy, dx in both
    )
    assert 0 < len(both) < len(bits)
    assert vols[0][y, x, d] == np.float32(differ / len(both))
    # a centre pixel under nodata is no candidate
    assert vols[0][11, 19, 0] == INVALID


def test_bad_census_windows_are_refused():
    from service.pipeline.matching_cost.fusion.spec import FusionSpec

    for w in (1, 4, 9):
        with pytest.raises(ValueError, match="census window"):
            Census(w)
        with pytest.raises(ValueError, match="census windows"):
            FusionSpec(aggregated=(0,), census=(w,))


def test_fused_census_inputs_come_after_the_ncc_ones():
    """A census window adds one cost (its three inputs after NCC's), recorded in the card's entry
    and read back; the cosine stays last and pruning ignores the census."""
    from service.inference import registry
    from service.pipeline.matching_cost.fusion.cost import FusedCost
    from service.pipeline.matching_cost.fusion.inputs import input_count
    from service.pipeline.matching_cost.fusion.spec import FusionSpec

    card = registry.get("msaff")
    left = _texture(40, 80, seed=3)
    right = np.roll(left, -4, axis=1)
    ok = np.ones(left.shape, bool)
    lo, hi = np.full(left.shape, -3, np.int32), np.full(left.shape, 10, np.int32)
    xs = {}
    for census in ((), (5,)):
        spec = FusionSpec(aggregated=(0,), census=census, prune=0.2)
        assert FusionSpec(**{**spec.__dict__}).as_card() == spec.as_card()
        assert spec.as_card()["census"] == list(census) and spec.prune_costs == (1 + len(census), 2 + len(census))
        cost = FusedCost(card, spec=spec, classifier=False)
        cost.prepare(left, right, ok, ok)
        blocks = list(cost.inputs(slice(0, 40), lo, hi))
        xs[census] = np.concatenate([b[2] for b in blocks], axis=1)
        assert xs[census].shape[0] == spec.inputs == input_count(3 + len(census))
    plain, with_census = xs[()], xs[(5,)]
    assert np.array_equal(with_census[:3], plain[:3]) and np.array_equal(with_census[6:], plain[3:])
    census_cost = Census(5)
    census_cost.prepare(left, right, ok, ok)
    vol = census_cost.volume(slice(0, 40), lo, hi).cost
    kept = np.concatenate([b[4] for b in blocks])
    assert np.array_equal(with_census[3], vol[kept])
    # the census alone, without NCC windows: its raw and aggregated costs in NCC's places
    alone = FusionSpec(windows=(), census=(5,), aggregated=(0,), prune=0.2)
    assert alone.inputs == input_count(3) and alone.as_card()["windows"] == []
    cost = FusedCost(card, spec=alone, classifier=False)
    cost.prepare(left, right, ok, ok)
    blocks = list(cost.inputs(slice(0, 40), lo, hi))
    kept = np.concatenate([b[4] for b in blocks])
    assert np.array_equal(np.concatenate([b[2] for b in blocks], axis=1)[0], vol[kept])


def test_an_aggregated_census_in_strips_gives_the_whole_levels_volumes():
    """``aggregated`` indexes the raw costs, census after NCC: its SGM-aggregated census is an
    input, and in row strips (``plan_rows``) every volume's rows are those of one pass."""
    from service.inference import registry
    from service.pipeline.matching_cost.fusion.cost import FusedCost
    from service.pipeline.matching_cost.fusion.spec import FusionSpec

    with pytest.raises(ValueError, match="must index"):
        FusionSpec(aggregated=(2,), census=(5,))
    spec = FusionSpec(aggregated=(0, 1), census=(5,), prune=0.2)
    assert spec.costs == 5 and spec.prune_costs == (2, 3, 4)
    card = registry.get("msaff")
    left = _texture(40, 72, seed=4)
    right = np.roll(left, -3, axis=1)
    ok = np.ones(left.shape, bool)
    lo, hi = np.full(left.shape, -4, np.int32), np.full(left.shape, 8, np.int32)
    cost = FusedCost(card, spec=spec, classifier=False)
    cost.prepare(left, right, ok, ok)
    whole, _ = cost.base_volumes(slice(0, 40), lo, hi)
    assert len(whole) == 5
    sgm_census = whole[3]
    inner = sgm_census[4:36, 12:68]
    assert (np.argmin(inner, axis=2) == 3 + 4).mean() > 0.99
    cost.plan_rows(lo, hi, [slice(0, 24), slice(24, 40)], [slice(0, 16), slice(16, 32), slice(32, 40)], 1e9)
    half = spec.range_window // 2
    top, _ = cost.base_volumes(slice(0, 24 + half), lo[: 24 + half], hi[: 24 + half])
    bottom, _ = cost.base_volumes(slice(24 - half, 40), lo[24 - half :], hi[24 - half :])
    cost.end_rows()
    for w, t, b in zip(whole, top, bottom, strict=True):
        np.testing.assert_allclose(np.concatenate([t[:24], b[half:]]), w, rtol=1e-5, atol=1e-6)
