"""End-to-end behaviour of the NCC pipeline on random-dot stereograms with exact truth."""

import numpy as np
import pytest

from service.pipeline.config import MatchConfig
from service.pipeline.intervals import interval_dtype, propagate, upsample_disparity
from service.pipeline.matcher import match
from service.pipeline.pyramid import coarsest_level, plan_levels
from service.synthetic import Plane, random_dot_scene, render


@pytest.fixture(scope="module")
def scene():
    return random_dot_scene(256, seed=1)


@pytest.fixture(scope="module")
def result(scene):
    return match(scene.left, scene.right, -16, 20)


def test_random_dots_accuracy(scene, result):
    ok = ~scene.occluded
    err = np.abs(result.disparity - scene.disparity)
    bad = float((err[ok] > 1).mean())
    print(f"non-occluded pixels off by more than 1 px: {100 * bad:.2f}%")
    assert len(result.levels) >= 2, "the scene must exercise the pyramid"
    assert bad <= 0.01
    assert np.nanmin(scene.disparity) < 0 < np.nanmax(scene.disparity)


def test_random_dots_occlusion(scene, result):
    occ = result.occlusion.astype(bool)
    truth = scene.occluded
    recall = (occ & truth).sum() / truth.sum()
    iou = (occ & truth).sum() / (occ | truth).sum()
    print(f"occlusion recall {100 * recall:.1f}%, IoU {100 * iou:.1f}%")
    assert truth.sum() > 500
    assert recall >= 0.70


def test_outputs_follow_the_contract(scene, result):
    assert result.disparity.dtype == np.float32 and result.disparity.shape == scene.left.shape
    assert np.isfinite(result.disparity).all(), "NaN only at nodata, and this pair has none"
    assert result.occlusion.dtype == np.uint8 and set(np.unique(result.occlusion)) <= {0, 1}
    assert (result.similarity >= 0).all() and (result.similarity <= 1).all()
    assert result.similarity[~scene.occluded].mean() > 0.8


def test_nodata_never_matches_and_gets_nan(scene):
    lv = np.ones(scene.left.shape, bool)
    lv[100:140, 60:90] = False
    rv = np.ones(scene.left.shape, bool)
    rv[:, :20] = False
    r = match(scene.left, scene.right, -16, 20, lv, rv)
    assert np.isnan(r.disparity[~lv]).all()
    assert np.isfinite(r.disparity[lv]).all()
    assert (r.occlusion[~lv] == 0).all()
    # a left pixel whose match lies in the right nodata band cannot be "matched" there
    x = np.arange(scene.left.shape[1])[None, :]
    into_nodata = lv & (np.rint(x - r.disparity) < 20) & (np.rint(x - r.disparity) >= 0)
    assert r.occlusion[into_nodata].mean() > 0.5


def test_row_strips_agree_with_one_strip(scene):
    """Strips change no bit (SGM's paths cross them with their state); before 2026-12-25 this
    accepted 99.5% of the pixels within 0.5 px."""
    whole = match(scene.left, scene.right, -16, 20)
    cfg = MatchConfig(memory_budget_mb=0.5)
    strips = match(scene.left, scene.right, -16, 20, config=cfg)
    assert max(lvl.strips or 0 for lvl in strips.levels) > 2 and all(lvl.strips == 1 for lvl in whole.levels)
    for name in ("disparity", "similarity", "occlusion", "mismatch"):
        assert np.array_equal(getattr(whole, name), getattr(strips, name), equal_nan=True), name


def test_views_in_threads_or_in_turn_give_the_same_maps(scene, result):
    for on in (False, True):
        r = match(scene.left, scene.right, -16, 20, config=MatchConfig(view_threads=on))
        for name in ("disparity", "similarity", "occlusion", "mismatch"):
            assert np.array_equal(getattr(r, name), getattr(result, name), equal_nan=True), name


def test_view_threads_is_checked():
    from service.pipeline.config import ConfigError

    with pytest.raises(ConfigError, match="view_threads"):
        MatchConfig(view_threads="yes")  # type: ignore[arg-type]


def test_a_noisy_pair_raises_the_full_resolution_ncc_penalties_only(scene, result):
    """Level 0 runs with ``NCC_PENALTIES`` times its pair's factor, coarser levels with their
    own: where noise drowns a faint texture the ramp's largest; 1 on a smooth texture. The
    stereogram's pixel-wise random dots read as noise to the estimator (factor above 1), and
    its accuracy stays (``test_random_dots_accuracy``). A bad ramp is refused."""
    from dataclasses import asdict

    from scipy.ndimage import gaussian_filter

    from service.pipeline.config import NCC_NOISE_ADAPTIVE, NCC_PENALTIES, ConfigError
    from service.pipeline.noise import noise_ratio

    def factors(r):
        assert r.levels[-1].index == 0 and len(r.levels) >= 2
        assert all(lvl.penalties == asdict(NCC_PENALTIES) for lvl in r.levels[:-1])
        return r.levels[-1].penalties["p1"] / NCC_PENALTIES.p1

    # the ramp's inside (its formula: tests of service.pipeline.noise), not recomputed here
    dots = factors(result)
    assert 1 < dots < NCC_NOISE_ADAPTIVE["max"]
    assert result.levels[-1].penalties == asdict(NCC_PENALTIES.scaled(dots))
    smooth_l, smooth_r = (gaussian_filter(v, 1.5) for v in (scene.left, scene.right))
    assert noise_ratio(smooth_l, smooth_r) < NCC_NOISE_ADAPTIVE["from"]
    assert factors(match(smooth_l, smooth_r, -16, 20)) == 1.0
    rng = np.random.default_rng(4)
    faint_l, faint_r = (
        (0.5 + 0.05 * (v - 0.5) + rng.normal(0, 3 / 255, v.shape)).astype(np.float32) for v in (smooth_l, smooth_r)
    )
    assert noise_ratio(faint_l, faint_r) > NCC_NOISE_ADAPTIVE["to"]
    assert factors(match(faint_l, faint_r, -16, 20)) == pytest.approx(NCC_NOISE_ADAPTIVE["max"])
    off = match(faint_l, faint_r, -16, 20, config=MatchConfig(ncc_noise_adaptive=None))
    assert factors(off) == 1.0
    with pytest.raises(ConfigError, match="ncc_noise_adaptive"):
        MatchConfig(ncc_noise_adaptive={"from": 0.8, "to": 0.5, "max": 2.0})


def test_the_upper_bound_reaches_further_than_the_lower_one():
    """With ``dilate_plane_up`` the nearer (upper) bound takes the coarse maximum over its own
    radius and the lower bound keeps ``dilate_plane``'s: a foreground step reaches 6 px into the
    background's upper bound, and the background reaches 3 px into the foreground's lower one."""
    coarse = np.zeros((16, 16), np.float32)
    coarse[:, 8:] = 10.0  # a foreground (disparity 20 at the finer level) from x = 16 on
    lo, hi = propagate(coarse, (32, 32), 0, 40, dilate_disp=0, dilate_plane=3, dilate_plane_up=6)
    same_lo, same_hi = propagate(coarse, (32, 32), 0, 40, dilate_disp=0, dilate_plane=3)
    np.testing.assert_array_equal(lo, same_lo)
    assert (hi[:, 10:16] == 20).all() and (hi[:, :10] == 0).all()
    assert (same_hi[:, 13:16] == 20).all() and (same_hi[:, :13] == 0).all()
    assert (lo[:, 16:19] == 0).all() and (lo[:, 19:] == 20).all()


def test_interval_propagation_keeps_the_truth():
    """On smooth scenes the true disparity stays inside every level's interval."""
    for seed in range(3):
        rng = np.random.default_rng(seed)
        planes = [Plane(float(rng.uniform(-20, 0)), float(rng.uniform(0, 0.08)), float(rng.uniform(-0.04, 0.04)))]
        s = render((256, 320), planes, seed=seed, noise=0.01)
        trace: list[dict] = []
        match(s.left, s.right, -40, 40, config=MatchConfig(levels=4), trace=trace)
        for t in trace[1:]:
            k = t["index"]
            truth = s.disparity[:: 2**k, :: 2**k] / 2**k
            lo, hi = t["lo"][: truth.shape[0], : truth.shape[1]], t["hi"][: truth.shape[0], : truth.shape[1]]
            inside = (lo <= np.floor(truth)) & (np.ceil(truth) <= hi)
            assert inside.all(), f"seed {seed} level {k}: {100 * (1 - inside.mean()):.2f}% lost"


def test_propagate_window_and_clipping():
    coarse = np.full((4, 4), 3.0, np.float32)
    coarse[0, 0] = 10.0
    lo, hi = propagate(coarse, (8, 8), -20, 18)
    assert lo.shape == (8, 8)
    assert hi[0, 0] == 18 and lo[7, 7] == 6 - 7 and hi[7, 7] == 6 + 7
    assert hi[6, 6] == 13  # the 7x7 window at (6, 6) reaches (3, 3) only
    nan = np.full((4, 4), np.nan, np.float32)
    lo, hi = propagate(nan, (8, 8), -5, 5)
    assert (lo == -5).all() and (hi == 5).all()


def test_upsample_is_nearest_times_two_with_edge_rows():
    rng = np.random.default_rng(3)
    coarse = rng.normal(0, 5, (5, 7)).astype(np.float32)
    coarse[1, 2] = np.nan
    for shape in ((10, 14), (9, 13), (12, 16), (3, 4)):  # even, odd, beyond twice the coarse, smaller
        ref = np.repeat(np.repeat(coarse, 2, axis=0), 2, axis=1)[: shape[0], : shape[1]]
        ref = np.pad(ref, ((0, shape[0] - ref.shape[0]), (0, shape[1] - ref.shape[1])), mode="edge")
        np.testing.assert_array_equal(upsample_disparity(coarse, shape), 2 * ref)


def test_intervals_are_int16_where_the_range_allows():
    coarse = np.full((4, 4), 3.0, np.float32)
    lo, hi = propagate(coarse, (8, 8), -300, 300)
    assert lo.dtype == hi.dtype == np.int16
    assert interval_dtype(-(2**14), 10) == np.int32
    lo, hi = propagate(coarse * 4000, (8, 8), -(2**15), 2**15)
    assert lo.dtype == np.int32 and (lo == 24000 - 7).all() and (hi == 24000 + 7).all()


def test_plan_levels():
    assert coarsest_level((375, 450), 0, 58) == 1
    assert coarsest_level((4096, 4096), -64, 64) == 2
    assert coarsest_level((4096, 4096), -100, 100) == 3
    assert coarsest_level((100, 100), -40, 40) == 0  # stops at about 64 px
    plan = plan_levels((4096, 4096), -64, 64)
    assert [lv.index for lv in plan] == [2, 1, 0]
    assert plan[0].disp_min == -16 and plan[0].disp_max == 16
    assert plan[-1].shape == (4096, 4096)


def test_the_upper_bound_keeps_the_raw_winners_of_flagged_pixels():
    """``flagged_raw``: a coarse pixel whose check failed hands its raw winner to the upper
    bound (the fill gave it the background), the lower bound and the other pixels keep theirs."""
    coarse = np.zeros((16, 16), np.float32)
    coarse[:, 12:] = 10.0  # a foreground from x = 24 at the finer level
    flagged = np.full((16, 16), np.nan, np.float32)
    flagged[:, 6:8] = 10.0  # its edge, filled with the background, whose raw winner saw it
    lo, hi = propagate(coarse, (32, 32), 0, 40, dilate_disp=0, dilate_plane=3, flagged_raw=flagged)
    plain_lo, plain_hi = propagate(coarse, (32, 32), 0, 40, dilate_disp=0, dilate_plane=3)
    np.testing.assert_array_equal(lo, plain_lo)
    assert (hi >= plain_hi).all()
    assert (hi[:, 9:19] == 20).all() and (plain_hi[:, 9:19] == 0).all()
    assert (hi[:, :9] == 0).all()
    nowhere = np.full((16, 16), np.nan, np.float32)
    same = propagate(coarse, (32, 32), 0, 40, dilate_disp=0, dilate_plane=3, flagged_raw=nowhere)
    np.testing.assert_array_equal(same[1], plain_hi)


def test_matcher_hands_flagged_raw_winners_to_the_upper_bounds():
    """``MatchConfig.upper_from_raw``: the finer level's lower bounds are those without it and
    its upper bounds are never lower (a layered scene with occlusions at its coarse level)."""
    s = render(
        (128, 192),
        [Plane(2.0, 0.0, 0.0), Plane(18.0, rect=(40, 30, 100, 90)), Plane(30.0, rect=(120, 50, 170, 110))],
        seed=3,
        noise=0.01,
    )
    traces = []
    for on in (True, False):
        trace: list[dict] = []
        match(s.left, s.right, 0, 40, config=MatchConfig(levels=2, upper_from_raw=on), trace=trace)
        traces.append(trace[-1])
    with_raw, without = traces
    np.testing.assert_array_equal(with_raw["lo"], without["lo"])
    assert (with_raw["hi"] >= without["hi"]).all()
    assert (with_raw["hi"] > without["hi"]).any()
