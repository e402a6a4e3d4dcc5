"""Unit tests of the pipeline steps against slow, obvious references: NCC, winner-take-all,
the left-right check, the filling of failed pixels and the NaN-aware median."""

import numpy as np
import pytest

from service.pipeline.disparity import winner_take_all
from service.pipeline.filters import median
from service.pipeline.matching_cost.ncc import ZeroMeanNCC
from service.pipeline.validation import fill_invalid, left_right_check
from service.pipeline.volume import INVALID


def _ncc_reference(left, right, lv, rv, y, x, d, window):
    """Zero-mean NCC of one cell, windows read with mirrored borders, as the cost (1 - ncc) / 2."""
    half = window // 2
    lp = np.pad(left.astype(np.float64), half, mode="symmetric")
    rp = np.pad(right.astype(np.float64), half, mode="symmetric")
    if not (0 <= x - d < left.shape[1]) or not (lv[y, x] and rv[y, x - d]):
        return None
    a = lp[y : y + window, x : x + window].ravel()
    b = rp[y : y + window, x - d : x - d + window].ravel()
    a, b = a - a.mean(), b - b.mean()
    eps = 1e-5
    ncc = (a * b).mean() / np.sqrt((a.var() + eps) * (b.var() + eps))
    return (1 - np.clip(ncc, -1, 1)) / 2


@pytest.mark.parametrize("window", [1, 3, 5])
def test_ncc_matches_a_per_cell_reference(window):
    rng = np.random.default_rng(0)
    h, w = 12, 20
    left = rng.random((h, w), dtype=np.float32)
    right = np.roll(left, -2, axis=1) + 0.05 * rng.random((h, w), dtype=np.float32)
    lv = np.ones((h, w), bool)
    rv = np.ones((h, w), bool)  # nodata: test_ncc_near_nodata_uses_the_valid_pairs_only
    lo = rng.integers(-3, 4, (h, w)).astype(np.int32)
    hi = lo + rng.integers(0, 4, (h, w)).astype(np.int32)
    cost = ZeroMeanNCC(window)
    cost.prepare(left, right, lv, rv)
    rows = slice(3, 9)
    vol = cost.volume(rows, lo[rows], hi[rows])
    checked = 0
    for yy in range(rows.stop - rows.start):
        y = rows.start + yy
        for x in range(w):
            for k in range(vol.band):
                d = int(vol.offset[yy, x]) + k
                got = vol.cost[yy, x, k]
                ref = _ncc_reference(left, right, lv, rv, y, x, d, window) if lo[y, x] <= d <= hi[y, x] else None
                if ref is None:
                    assert got == INVALID, (y, x, d)
                else:
                    assert got == pytest.approx(ref, abs=2e-3 if window > 1 else 1e-3), (y, x, d)
                    checked += 1
    assert checked > 200


def test_ncc_window_must_be_odd():
    with pytest.raises(ValueError, match="odd"):
        ZeroMeanNCC(4)


def test_winner_take_all_refines_a_parabola_and_marks_empty_pixels():
    k = np.arange(7, dtype=np.float32)
    true = 3.3  # a parabola's minimum between candidates 3 and 4
    agg = np.empty((2, 2, 7), np.float32)
    agg[...] = (k - true) ** 2
    agg[1, 1] = INVALID  # no candidate at all
    offset = np.array([[-2, 0], [5, 0]], np.int32)
    disp, idx, has = winner_take_all(agg, offset)
    assert has.tolist() == [[True, True], [True, False]]
    assert idx[0, 0] == 3
    assert disp[0, 0] == pytest.approx(-2 + true, abs=1e-5)
    assert disp[1, 0] == pytest.approx(5 + true, abs=1e-5)
    assert np.isnan(disp[1, 1])


def test_winner_take_all_keeps_band_edges_unrefined():
    agg = np.array([[[0.0, 1.0, 2.0]]], np.float32)
    disp, idx, _ = winner_take_all(agg, np.zeros((1, 1), np.int32))
    assert idx[0, 0] == 0 and disp[0, 0] == 0.0


def test_left_right_check_tells_occluded_from_mismatched():
    # one row of 10 px, every left pixel at d = 2 and every right pixel at d = 2 (consistent),
    # except left x = 7 at d = 0, whose right match (x = 7) says 2
    dl = np.full((1, 10), 2.0, np.float32)
    dr = np.full((1, 10), 2.0, np.float32)
    dl[0, 7] = 0.0
    occluded, mismatched = left_right_check(dl, dr, threshold=0.5)
    # left 0 and 1 match right -2 and -1: outside, and no right pixel maps onto them (xr + 2 >= 2)
    assert occluded[0, :2].all() and not mismatched[0, :2].any()
    # left 7 fails, but right 5 maps onto it (5 + 2): it could have been matched
    assert mismatched[0, 7] and not occluded[0, 7]
    others = np.ones(10, bool)
    others[[0, 1, 7]] = False
    assert not (occluded | mismatched)[0, others].any()


def test_left_right_check_ignores_nodata():
    dl = np.full((2, 6), 1.0, np.float32)
    dl[0, 3] = np.nan
    occluded, mismatched = left_right_check(dl, dl.copy(), 1.0)
    assert not occluded[0, 3] and not mismatched[0, 3]


def test_fill_takes_the_background_for_occlusions_and_the_median_for_mismatches():
    disp = np.array([[10.0, 10.0, 99.0, 99.0, 3.0, 3.0, 50.0, 4.0, 4.0]], np.float32)
    occ = np.zeros_like(disp, bool)
    mis = np.zeros_like(disp, bool)
    occ[0, 2:4] = True  # between 10 (left) and 3 (right): background is 3
    mis[0, 6] = True  # between 3 and 4, own 50: median 4
    out = fill_invalid(disp, occ, mis, np.ones_like(occ))
    assert out[0, 2:4].tolist() == [3.0, 3.0]
    assert out[0, 6] == 4.0
    assert out[0, [0, 1, 4, 5, 7, 8]].tolist() == disp[0, [0, 1, 4, 5, 7, 8]].tolist()


def test_fill_leaves_invalid_pixels_and_rows_without_support():
    disp = np.array([[5.0, 1.0, 5.0], [7.0, 7.0, 7.0]], np.float32)
    occ = np.array([[False, True, False], [True, True, True]])
    valid = np.array([[True, False, True], [True, True, True]])
    out = fill_invalid(disp, occ, np.zeros_like(occ), valid)
    assert out[0, 1] == 1.0  # not valid: not filled
    assert out[1].tolist() == [7.0, 7.0, 7.0]  # no kept value on the row: left as it is


def test_median_matches_scipy_away_from_nan_and_keeps_pixels_near_nan():
    from scipy.ndimage import median_filter

    rng = np.random.default_rng(1)
    disp = rng.random((9, 9)).astype(np.float32)
    disp[0, 0] = np.nan
    out = median(disp, 3)
    ref = median_filter(np.nan_to_num(disp), size=3, mode="nearest")
    assert np.allclose(out[3:, 3:], ref[3:, 3:])
    assert np.isnan(out[0, 0])
    assert out[1, 1] == disp[1, 1]  # a NaN in its window: kept
    assert median(disp, 1) is disp


@pytest.mark.parametrize("rows", [(0, 7), (5, 17), (13, 20), (0, 20)])
def test_ncc_strips_give_the_rows_of_the_whole_level(rows):
    """Window statistics computed per strip (with the image's symmetric borders) equal those of
    the whole level: a strip's volume is the whole volume's rows."""
    rng = np.random.default_rng(3)
    left, right = rng.random((2, 20, 40), dtype=np.float32)
    lv, rv = rng.random((2, 20, 40)) > 0.1
    cost = ZeroMeanNCC(5)
    cost.prepare(left, right, lv, rv)
    lo = np.full((20, 40), -3, np.int32)
    hi = np.full((20, 40), 6, np.int32)
    whole = cost.volume(slice(0, 20), lo, hi)
    a, b = rows
    part = cost.volume(slice(a, b), lo[a:b], hi[a:b])
    np.testing.assert_allclose(part.cost, whole.cost[a:b], atol=2e-6)


def test_strips_cover_every_row_once_and_keep_to_the_budget():
    from service.pipeline.strips import MIN_STRIP_ROWS, plan_strips, strip_bytes

    rng = np.random.default_rng(0)
    row_band = rng.integers(5, 40, 300)
    row_band[100:110] = 250  # a few rows with a wide interval: only their strip pays for it
    strips = plan_strips(row_band, 500, 64, 32)
    assert strips[0][0] == 0 and strips[-1][1] == 300
    assert all(a[1] == b[0] for a, b in zip(strips, strips[1:]))
    for r0, r1, e0, e1 in strips:
        assert e0 == max(0, r0 - 32) and e1 == min(300, r1 + 32)
        band = int(row_band[e0:e1].max())
        assert strip_bytes(e1 - e0, 500, band) <= 64 * 2**20 or r1 - r0 == min(MIN_STRIP_ROWS, 300 - r0)
    narrow = [r1 - r0 for r0, r1, e0, e1 in strips[:-1] if row_band[e0:e1].max() < 250]
    wide = [r1 - r0 for r0, r1, e0, e1 in strips if row_band[e0:e1].max() == 250]
    assert min(narrow) > max(wide)  # strips away from the wide rows are taller
    assert plan_strips(row_band, 500, 1e6, 32) == [(0, 300, 0, 300)]  # fits: one strip, no margins


def _masked_reference(left, right, lv, rv, y, x, d, window):
    """Zero-mean NCC of one cell over the pixel pairs valid in both windows (symmetric borders)."""
    half = window // 2
    lp = np.pad(left.astype(np.float64), half, mode="symmetric")
    rp = np.pad(right.astype(np.float64), half, mode="symmetric")
    lvp = np.pad(lv, half, mode="symmetric")
    rvp = np.pad(rv, half, mode="symmetric")
    a = lp[y : y + window, x : x + window].ravel()
    b = rp[y : y + window, x - d : x - d + window].ravel()
    both = (lvp[y : y + window, x : x + window] & rvp[y : y + window, x - d : x - d + window]).ravel()
    if both.sum() < max(3, window * window / 3):
        return None
    a, b = a[both], b[both]
    a, b = a - a.mean(), b - b.mean()
    eps = 1e-5
    ncc = (a * b).mean() / np.sqrt((a.var() + eps) * (b.var() + eps))
    return (1 - np.clip(ncc, -1, 1)) / 2


def test_ncc_near_nodata_uses_the_valid_pairs_only():
    rng = np.random.default_rng(5)
    h, w = 16, 30
    left = rng.random((h, w), dtype=np.float32)
    right = np.roll(left, -2, axis=1) + 0.05 * rng.random((h, w), dtype=np.float32)
    lv = np.ones((h, w), bool)
    rv = np.ones((h, w), bool)
    lv[4:9, 6:11] = False  # a hole in each view
    rv[9:13, 18:22] = False
    lv[:, :2] = False  # a border
    left[~lv] = 0.0  # fill values must not matter
    right[~rv] = 1.0
    cost = ZeroMeanNCC(5)
    cost.prepare(left, right, lv, rv)
    lo = np.full((h, w), -1, np.int32)
    hi = np.full((h, w), 4, np.int32)
    vol = cost.volume(slice(0, h), lo, hi)
    checked = 0
    for y in range(h):
        for x in range(w):
            for k in range(vol.band):
                d = int(vol.offset[y, x]) + k
                inside = 0 <= x - d < w and lv[y, x] and rv[y, x - d]
                ref = _masked_reference(left, right, lv, rv, y, x, d, 5) if inside else None
                got = vol.cost[y, x, k]
                if ref is None:
                    assert got == INVALID, (y, x, d)
                else:
                    assert got == pytest.approx(ref, abs=2e-3), (y, x, d)
                    checked += 1
    assert checked > 1500


def _same_cells(blocks, vol):
    """Row blocks hold exactly the banded volume's cells (by disparity), INVALID elsewhere."""
    from service.pipeline.volume import INVALID_THRESHOLD

    for b in blocks:
        rows, kb, w = b.cost.shape
        for yy in range(rows):
            y = b.r0 + yy
            for x in range(w):
                want = {int(vol.offset[y, x]) + k: vol.cost[y, x, k] for k in range(vol.band)}
                for j in range(kb):
                    got = b.cost[yy, j, x]
                    ref = want.get(b.offset + j, INVALID)
                    if ref >= INVALID_THRESHOLD:
                        assert got >= INVALID_THRESHOLD, (y, x, b.offset + j)
                    else:
                        assert got == ref, (y, x, b.offset + j)
                assert all(d - b.offset in range(kb) for d, c in want.items() if c < INVALID_THRESHOLD)


def test_ncc_row_blocks_hold_the_volume_cells():
    """NCC fills SGM's row blocks directly; they hold the cells of its banded volume, with the
    nodata, border and interval rules of the volume (and the generic conversion agrees)."""
    from service.pipeline.volume import ROW_BLOCK, to_blocks

    rng = np.random.default_rng(9)
    h, w = 2 * ROW_BLOCK + 5, 40
    left = rng.random((h, w), dtype=np.float32)
    right = np.roll(left, -3, axis=1) + 0.05 * rng.random((h, w), dtype=np.float32)
    lv = rng.random((h, w)) > 0.05
    rv = rng.random((h, w)) > 0.05
    lo = (rng.integers(-4, 5, (h, w)) + (np.arange(h) // 8)[:, None]).astype(np.int32)
    hi = lo + rng.integers(-1, 6, (h, w)).astype(np.int32)  # some empty intervals
    cost = ZeroMeanNCC(5)
    cost.prepare(left, right, lv, rv)
    rows = slice(2, h)
    vol = cost.volume(rows, lo[rows], hi[rows])
    direct = cost.blocks(rows, lo[rows], hi[rows])
    assert [b.r0 for b in direct] == list(range(0, h - 2, ROW_BLOCK))
    _same_cells(direct, vol)
    _same_cells(to_blocks(vol), vol)


def test_winner_take_all_of_row_blocks_is_that_of_the_volume():
    from service.pipeline.disparity import winner_take_all_blocks
    from service.pipeline.sgm import Penalties, aggregate, aggregate_blocks
    from service.pipeline.volume import BandedVolume, to_blocks

    rng = np.random.default_rng(4)
    h, w, k = 37, 23, 7
    cost = rng.random((h, w, k)).astype(np.float32)
    cost[rng.random((h, w, k)) < 0.2] = INVALID
    cost[5, 3] = INVALID  # a pixel without any candidate
    vol = BandedVolume(cost, rng.integers(-3, 4, (h, w)).astype(np.int32))
    pen = Penalties(p1=0.1, p2=0.4)
    d_ref, _, has_ref = winner_take_all(aggregate(vol, pen), vol.offset)
    d, has = winner_take_all_blocks(aggregate_blocks(to_blocks(vol), pen), (h, w))
    assert np.array_equal(has, has_ref) and not has[5, 3]
    np.testing.assert_allclose(d[has], d_ref[has], atol=1e-5)
    assert np.isnan(d[~has]).all()


@pytest.mark.parametrize("kernels", ["numpy", "numba"])
def test_blocks_cells_puts_each_block_cell_on_its_pixels_band(monkeypatch, kernels):
    """``volume.blocks_cells`` against a per-cell reference, gathering a few cells at a time
    (``GATHER_CELLS``, the NumPy gather) so that chunks split the row blocks; cells outside a
    block's band and rows no block covers are INVALID; both kernels."""
    from service.pipeline import volume

    monkeypatch.setattr(volume, "GATHER_CELLS", 40)
    rng = np.random.default_rng(7)
    h, w = 37, 11
    lo = rng.integers(-6, 6, (h, w))
    hi = lo + rng.integers(-1, 9, (h, w))
    parts = [
        (r0, r1, off, rng.random((r1 - r0, k, w)).astype(np.float32))
        for r0, r1, off, k in volume.block_spans(lo, hi)
        if r0 < 32  # the last rows have no block
    ]
    offset, band = volume.banded_layout(lo, hi)
    got = volume.blocks_cells(parts, offset, band, kernels)
    want = np.full((h, w, band), volume.INVALID, np.float32)
    for r0, r1, off, cells in parts:
        for y in range(r0, r1):
            for x in range(w):
                for k in range(band):
                    j = offset[y, x] + k - off
                    if 0 <= j < cells.shape[1]:
                        want[y, x, k] = cells[y - r0, j, x]
    np.testing.assert_array_equal(got, want)


def test_timings_add_each_blocks_seconds_to_its_stage():
    import time

    from service.pipeline.timings import Timings

    t, view = Timings(), Timings()
    with t.stage("sgm"):
        time.sleep(0.02)
    with t.stage("sgm"):
        pass
    with view.stage("cost"):
        time.sleep(0.01)
    assert t["sgm"] >= 0.02 and t["cost"] == 0.0
    t.add(view)
    assert t["cost"] >= 0.01 and not view
    try:
        with t.stage("validation"):
            raise ValueError
    except ValueError:
        pass
    assert "validation" in t  # a stage that raised is counted too
