"""The compiled kernels (numba) against the NumPy reference: the same sums, states and maps, bit
for bit, on random and ragged volumes with nodata, on strips with carried states and through
the whole matcher; and the switch that chooses them."""

import numpy as np
import pytest

from service.pipeline.config import ConfigError, MatchConfig
from service.pipeline.kernels import KernelsError, numba_status, resolve
from service.pipeline.matcher import match
from service.pipeline.sgm import (
    DIRECTIONS_4,
    DIRECTIONS_8,
    Penalties,
    aggregate_banded,
    aggregate_blocks,
    sums_volume,
    vertical_states,
)
from service.pipeline.volume import INVALID, ROW_BLOCK, BandedVolume, to_blocks
from service.synthetic import random_dot_scene

pytestmark = pytest.mark.skipif(numba_status() is not None, reason=f"numba cannot run here: {numba_status()}")

FORMS = {
    "constant": Penalties(p1=0.15, p2=0.6),
    "adaptive": Penalties.edge_adaptive(p1=0.4, p2=1.0, beta=0.1, floor=0.3),
    "edges": Penalties.two_image_edges(p1=0.2, p2=0.9, tau=0.3, q1=3.0, q2=2.0, vertical=1.5),
}


def ragged(rng: np.random.Generator, h: int = 3 * ROW_BLOCK + 5, w: int = 23, k: int = 7) -> BandedVolume:
    """Blocks on drifting bands, scattered non-candidates and a nodata hole (no candidate at all)."""
    cost = rng.random((h, w, k), dtype=np.float32)
    width = rng.integers(0, k + 1, (h, w))
    cost[np.arange(k)[None, None, :] >= width[:, :, None]] = INVALID
    cost[rng.random((h, w, k)) < 0.05] = INVALID
    cost[10:22, 4:9] = INVALID
    drift = (np.arange(h) // 6)[:, None] * 3 - 8
    return BandedVolume(cost, (drift + rng.integers(-3, 4, (h, w))).astype(np.int32))


def images(rng: np.random.Generator, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    return rng.random(shape, dtype=np.float32), rng.random(shape, dtype=np.float32)


@pytest.mark.parametrize("form", list(FORMS))
@pytest.mark.parametrize("directions", [DIRECTIONS_8, DIRECTIONS_4], ids=["8", "4"])
@pytest.mark.parametrize("dense", [False, True], ids=["ragged", "dense"])
def test_sums_are_bit_for_bit_the_reference(form, directions, dense):
    rng = np.random.default_rng(7)
    vol = ragged(rng)
    if dense:
        cost = rng.random((40, 31, 9), dtype=np.float32)
        cost[rng.random(cost.shape) < 0.05] = INVALID
        cost[3:9, 20:25] = INVALID  # a nodata hole
        vol = BandedVolume(cost, np.full((40, 31), -2, np.int32))
    guide, other = images(rng, vol.shape[:2])
    pen = FORMS[form]
    ref = aggregate_blocks(to_blocks(vol), pen, guide, directions, other, kernels="numpy")
    got = aggregate_blocks(to_blocks(vol), pen, guide, directions, other, kernels="numba")
    assert len(ref) == len(got)
    for a, b in zip(ref, got):
        assert (a.r0, a.r1, a.offset) == (b.r0, b.r1, b.offset)
        np.testing.assert_array_equal(a.sums, b.sums)
    assert any((a.sums >= 1e29).any() for a in ref), "the volume must hold non-candidates"


@pytest.mark.parametrize("form", list(FORMS))
def test_sums_do_not_depend_on_the_threads_that_cut_the_rows(form):
    """Vertical rows are cut into one column chunk per thread: the diagonal paths cross the cuts,
    and the sums must be the reference's whatever the cut."""
    import numba

    rng = np.random.default_rng(3)
    cost = rng.random((12, 2 * 64 + 37, 5), dtype=np.float32)
    cost[rng.random(cost.shape) < 0.05] = INVALID
    vol = BandedVolume(cost, rng.integers(-2, 3, cost.shape[:2]).astype(np.int32))
    guide, other = images(rng, vol.shape[:2])
    ref = aggregate_blocks(to_blocks(vol), FORMS[form], guide, DIRECTIONS_8, other, kernels="numpy")
    before = numba.get_num_threads()
    try:
        for threads in range(1, numba.config.NUMBA_NUM_THREADS + 1):
            numba.set_num_threads(threads)
            got = aggregate_blocks(to_blocks(vol), FORMS[form], guide, DIRECTIONS_8, other, kernels="numba")
            for a, b in zip(ref, got):
                np.testing.assert_array_equal(a.sums, b.sums, err_msg=f"{threads} threads")
    finally:
        numba.set_num_threads(before)


@pytest.mark.parametrize("form", list(FORMS))
def test_strip_states_and_sums_are_the_reference(form):
    """Entering a strip with carried states, keeping states at chosen rows, and the upward
    scan alone (``vertical_states``): the same arrays from both kernels."""
    rng = np.random.default_rng(11)
    vol = ragged(rng, h=4 * ROW_BLOCK + 3)
    guide, other = images(rng, vol.shape[:2])
    pen = FORMS[form]
    a, b = ROW_BLOCK, 3 * ROW_BLOCK
    piece = to_blocks(BandedVolume(vol.cost[a:b], vol.offset[a:b]))
    above = to_blocks(BandedVolume(vol.cost[:a], vol.offset[:a]))
    below = to_blocks(BandedVolume(vol.cost[b:], vol.offset[b:]))
    out = {}
    for kernels in ("numpy", "numba"):
        down = vertical_states(above, pen, guide, DIRECTIONS_8, other, 0, 1, None, {a - 1, 5}, kernels)
        up = vertical_states(below, pen, guide, DIRECTIONS_8, other, b, -1, None, {b, b + 7}, kernels)
        kept: dict = {}
        keep = {1: {a + 3, b - 1}, -1: {a, a + ROW_BLOCK}}
        sums = aggregate_blocks(
            piece, pen, guide, DIRECTIONS_8, other, a, {1: down[a - 1], -1: up[b]}, keep, kept, kernels
        )
        out[kernels] = (down, up, kept, sums)
    for ref, got in zip(out["numpy"][:3], out["numba"][:3]):
        assert ref.keys() == got.keys()
        for key in ref:
            assert ref[key].offset == got[key].offset
            np.testing.assert_array_equal(ref[key].values, got[key].values)
    for x, y in zip(out["numpy"][3], out["numba"][3]):
        np.testing.assert_array_equal(x.sums, y.sums)


def interval_ends(vol: BandedVolume) -> np.ndarray:
    """Each pixel's last candidate disparity (its offset - 1 where it has none): every cell
    beyond it is INVALID, as ``aggregate_banded`` requires."""
    valid = vol.cost < 1e29
    k = vol.band
    last = np.where(valid.any(axis=2), k - 1 - np.argmax(valid[:, :, ::-1], axis=2), -1)
    return vol.offset + last


@pytest.mark.parametrize("form", ["constant", "adaptive"])
@pytest.mark.parametrize("directions", [DIRECTIONS_8, DIRECTIONS_4], ids=["8", "4"])
def test_banded_sums_are_the_row_blocks(form, directions):
    """SGM on each pixel's own interval (``kernels.banded``): the row blocks' reference sums put
    on the banded layout and scaled, bit for bit, on a ragged volume (empty intervals, scattered
    non-candidates inside them, a hole), whole and as a strip entering with the states of the
    rows around it."""
    rng = np.random.default_rng(5)
    vol = ragged(rng, h=4 * ROW_BLOCK + 3)
    guide, _ = images(rng, vol.shape[:2])
    pen = FORMS[form]
    hi = interval_ends(vol)
    assert (hi < vol.offset).any() and (hi < vol.offset + vol.band - 1).any()
    scale = 1.0 / len(directions)
    ref = sums_volume(aggregate_blocks(to_blocks(vol), pen, guide, directions, kernels="numpy"), vol)
    ref *= np.float32(scale)
    got = aggregate_banded(vol, hi, pen, guide, directions, scale=scale, kernels="numba")
    np.testing.assert_array_equal(ref, got)
    a, b = ROW_BLOCK, 3 * ROW_BLOCK
    piece = BandedVolume(vol.cost[a:b], vol.offset[a:b])
    above = to_blocks(BandedVolume(vol.cost[:a], vol.offset[:a]))
    below = to_blocks(BandedVolume(vol.cost[b:], vol.offset[b:]))
    enter = {
        1: vertical_states(above, pen, guide, directions, None, 0, 1, None, {a - 1}, "numpy")[a - 1],
        -1: vertical_states(below, pen, guide, directions, None, b, -1, None, {b}, "numpy")[b],
    }
    ref = sums_volume(
        aggregate_blocks(to_blocks(piece), pen, guide, directions, None, a, enter, kernels="numpy"), piece
    )
    ref *= np.float32(scale)
    got = aggregate_banded(piece, hi[a:b], pen, guide, directions, a, enter, scale, "numba")
    np.testing.assert_array_equal(ref, got)


@pytest.mark.parametrize("cost", ["census3", "census5", "census7", "bt", "ncc3", "ncc7"])
@pytest.mark.parametrize("nodata", [False, True], ids=["whole", "nodata"])
def test_window_cost_blocks_are_the_reference(cost, nodata):
    """Census codes and census, BT and NCC blocks filled cell by cell by the kernels: the same
    costs and candidates as the reference's disparity boxes, on ragged intervals (some empty),
    strips at the top and the bottom of the level and, with nodata, holes in both views (NCC's
    windows over the valid pairs, and too few of them)."""
    from service.pipeline.matching_cost.census import Census
    from service.pipeline.matching_cost.ncc import ZeroMeanNCC
    from service.pipeline.matching_cost.pixelwise import BirchfieldTomasi

    rng = np.random.default_rng(11)
    h, w = 3 * ROW_BLOCK + 7, 150
    left, right = images(rng, (h, w))
    lv, rv = np.ones((h, w), bool), np.ones((h, w), bool)
    if nodata:
        lv[5:14, 20:31] = False
        lv[30:45, 60:90] = rng.random((15, 30)) < 0.3  # sparse: windows with too few valid pairs
        rv[rng.random((h, w)) < 0.03] = False
    lo = rng.integers(-6, 30, (h, w)).astype(np.int32)
    hi = lo + rng.integers(-1, 12, (h, w)).astype(np.int32)  # hi < lo: no interval
    for rows in (slice(0, h - 5), slice(ROW_BLOCK + 3, h)):  # both borders of the level
        got, banded = {}, {}
        for kernels in ("numpy", "numba"):
            size = int(cost[-1]) if cost[-1].isdigit() else 0
            c = Census(size) if cost.startswith("census") else ZeroMeanNCC(size) if size else BirchfieldTomasi()
            c.kernels = kernels
            c.prepare(left, right, lv, rv)
            got[kernels] = c.blocks(rows, lo[rows], hi[rows])
            banded[kernels] = c.volume(rows, lo[rows], hi[rows])  # numba: written on the banded layout
        np.testing.assert_array_equal(banded["numpy"].offset, banded["numba"].offset)
        np.testing.assert_array_equal(banded["numpy"].cost, banded["numba"].cost)
        assert len(got["numpy"]) == len(got["numba"])
        for a, b in zip(got["numpy"], got["numba"]):
            assert (a.r0, a.r1, a.offset) == (b.r0, b.r1, b.offset)
            np.testing.assert_array_equal(a.cost, b.cost)
        assert any((a.cost < 1e29).any() and (a.cost >= 1e29).any() for a in got["numpy"])


def test_to_blocks_is_the_reference():
    """A banded volume cut into row blocks: the same spans and cells, with NaN costs (copied, no
    candidates), pixels without any candidate and a whole block without one."""
    rng = np.random.default_rng(9)
    vol = ragged(rng)
    vol.cost[rng.random(vol.cost.shape) < 0.02] = np.nan
    vol.cost[ROW_BLOCK : 2 * ROW_BLOCK] = INVALID  # a block without candidates
    ref = to_blocks(vol, kernels="numpy")
    got = to_blocks(vol, kernels="numba")
    assert len(ref) == len(got)
    for a, b in zip(ref, got):
        assert (a.r0, a.r1, a.offset) == (b.r0, b.r1, b.offset)
        np.testing.assert_array_equal(a.cost, b.cost)
    assert ref[1].cost.shape[1] == 1 and ref[0].cost.shape[1] > 1


@pytest.mark.parametrize("band", [1, 2, 3, 8])
def test_winners_are_the_reference(band):
    """Winner-take-all and its parabola on SGM sums in row blocks: ties (the first wins), NaN (it
    wins, as in np.argmin), non-candidates beside the winner and pixels without any."""
    from service.pipeline.disparity import winner_take_all_blocks
    from service.pipeline.sgm import BlockSums

    rng = np.random.default_rng(5)
    blocks = []
    for r0 in range(0, 2 * ROW_BLOCK + 3, ROW_BLOCK):
        r1 = min(2 * ROW_BLOCK + 3, r0 + ROW_BLOCK)
        sums = rng.random((r1 - r0, band, 37), dtype=np.float32) * 4
        sums[rng.random(sums.shape) < 0.15] = INVALID
        sums[:, :, 30:] = INVALID  # pixels without a candidate
        sums[0, :, 0] = np.float32(1.5)  # a tie over the whole band
        sums[1, band // 2, 1] = np.nan
        sums[2, :, 2] = np.round(sums[2, :, 2])  # ties beside the winner
        blocks.append(BlockSums(r0, r1, int(rng.integers(-5, 6)), sums))
    shape = (2 * ROW_BLOCK + 3, 37)
    ref = winner_take_all_blocks(blocks, shape, "numpy")
    got = winner_take_all_blocks(blocks, shape, "numba")
    for a, b in zip(ref, got):
        np.testing.assert_array_equal(a, b)
    assert ref[1].any() and not ref[1].all()


@pytest.mark.parametrize("band", [1, 3, 9])
def test_pixel_stats_are_the_reference(band):
    """The fused cost's per-pixel statistics: candidates (where every cost has one, NaN none),
    best, margin (bands too narrow for a second candidate included) and the winner range."""
    from service.pipeline.matching_cost.fusion.inputs import pixel_stats

    rng = np.random.default_rng(3)
    h, w = 2 * ROW_BLOCK + 3, 19
    costs = [rng.random((h, w, band), dtype=np.float32) for _ in range(3)]
    costs[0][rng.random((h, w, band)) < 0.2] = INVALID
    costs[1][rng.random((h, w, band)) < 0.05] = np.nan
    costs[2][4:9, 3:7] = INVALID  # pixels without a candidate
    costs[2][0, 0, :] = np.float32(0.5)  # ties: the first cell wins
    offset = rng.integers(-4, 5, (h, w)).astype(np.int32)
    ends = offset + rng.integers(-1, band, (h, w))  # ragged intervals, some empty
    cut = [c.copy() for c in costs]
    for c in cut:
        c[np.arange(band)[None, None, :] > (ends - offset)[:, :, None]] = INVALID
    ref = pixel_stats(costs, offset, 5, kernels="numpy")
    got = pixel_stats(costs, offset, 5, kernels="numba")
    ref_cut = pixel_stats(cut, offset, 5, kernels="numpy")
    got_cut = pixel_stats(cut, offset, 5, kernels="numba", hi=ends)  # reads each pixel's interval only
    # beyond each pixel's interval no cell is a candidate, whatever the volumes hold there
    got_uncut = pixel_stats(costs, offset, 5, kernels="numba", hi=ends)
    for r, g in ((ref, got), (ref_cut, got_cut), (ref_cut, got_uncut)):
        np.testing.assert_array_equal(r.valid, g.valid)
        for a, b in zip(r.best + r.margin + [r.wmin, r.wmax], g.best + g.margin + [g.wmin, g.wmax]):
            np.testing.assert_array_equal(a, b)
    assert not ref.valid[4:9, 3:7].any() and ref.valid.any()


@pytest.mark.parametrize(("radius", "sigma_grey", "sigma_px"), [(1, 0.1, 2.0), (3, 0.03, 4.0), (5, 0.05, 3.0)])
def test_weighted_median_is_the_reference(radius, sigma_grey, sigma_px):
    """The guided weighted median: the same map bit for bit, with NaN pixels and neighbours,
    negative values and signed zeros (keys in the reference's order), flat patches (ties fall
    by slot) and a row with no finite pixel."""
    from service.pipeline.filters import weighted_median

    rng = np.random.default_rng(13)
    h, w = 61, 87
    x = np.arange(w)[None, :]
    disp = (4 * np.sin(x / 9.0) + (x > 40) * 6 + rng.normal(0, 0.4, (h, w))).astype(np.float32)
    disp[rng.random((h, w)) < 0.05] = np.nan
    disp[10:20, 10:30] = np.float32(-2.5)
    disp[25, :] = np.float32(-0.0)
    disp[26, ::2] = np.float32(0.0)
    disp[40, :] = np.nan
    guide = rng.random((h, w), dtype=np.float32)
    guide[30:50, 50:70] = np.float32(0.5)
    ref = weighted_median(disp, guide, radius, sigma_grey, sigma_px, kernels="numpy")
    got = weighted_median(disp, guide, radius, sigma_grey, sigma_px, kernels="numba")
    np.testing.assert_array_equal(ref, got)
    assert not np.array_equal(ref, disp, equal_nan=True)


@pytest.mark.parametrize("threshold", [1.0, 0.5, 2.0])
def test_left_right_check_and_fill_are_the_reference(threshold):
    """The left-right check's occluded and mismatched masks and the fill of the failed pixels:
    the same, with NaN in both maps, matches outside the image, halves that round to even and
    rows with no kept pixel."""
    from service.pipeline.validation import fill_invalid, left_right_check

    rng = np.random.default_rng(17)
    h, w = 40, 90
    x = np.arange(w)[None, :]
    dl = (6 + 4 * np.sin(x / 11.0) + rng.normal(0, 0.8, (h, w))).astype(np.float32)
    dl[rng.random((h, w)) < 0.05] = np.nan
    dl[3, ::3] = np.float32(2.5)  # x - d at a half: rounds to even
    dr = (6 + 4 * np.sin((x + 6) / 11.0) + rng.normal(0, 0.8, (h, w))).astype(np.float32)
    dr[rng.random((h, w)) < 0.05] = np.nan
    dr[7] = np.nan  # a row no right pixel reaches
    valid = rng.random((h, w)) > 0.1
    ref = left_right_check(dl, dr, threshold, "numpy")
    got = left_right_check(dl, dr, threshold, "numba")
    for a, b in zip(ref, got):
        np.testing.assert_array_equal(a, b)
    occ, mism = ref
    assert occ.any() and mism.any()
    filled = [fill_invalid(dl, occ, mism, valid, k) for k in ("numpy", "numba")]
    np.testing.assert_array_equal(filled[0], filled[1])
    assert not np.array_equal(filled[0], dl, equal_nan=True)


@pytest.fixture(scope="module")
def scene():
    return random_dot_scene(160, seed=5)


@pytest.mark.parametrize("budget", [2048.0, 0.4], ids=["one-strip", "strips"])
def test_ncc_maps_are_the_same_with_either_kernels(scene, budget):
    lv = np.ones(scene.left.shape, bool)
    lv[50:70, 30:60] = False
    rv = np.ones(scene.left.shape, bool)
    rv[:, :12] = False
    runs = {
        k: match(scene.left, scene.right, -16, 20, lv, rv, MatchConfig(kernels=k, memory_budget_mb=budget))
        for k in ("numpy", "numba")
    }
    assert runs["numba"].kernels == "numba" and runs["numpy"].kernels == "numpy"
    if budget < 1:
        assert max(lvl.strips for lvl in runs["numba"].levels) > 1, "the budget must cut a level into strips"
    for name in ("disparity", "similarity", "occlusion", "mismatch"):
        assert np.array_equal(getattr(runs["numpy"], name), getattr(runs["numba"], name), equal_nan=True), name


@pytest.mark.parametrize("budget", [2048.0, 3.0], ids=["one-strip", "strips"])
def test_the_fused_default_gives_the_same_maps_with_either_kernels(scene, budget):
    """The shipped default (fused cost: its inputs written and aggregated on the banded layout,
    the level's SGM, edge penalties), in one strip and, with nodata, in many."""
    from service.inference import registry

    name = registry.default_model()
    if name is None or registry.get(name).fusion is None:
        pytest.fail("the shipped models must include the fused default")
    cfg = {"model": name, "similarity": "fused", "learned_levels": (0,)}
    lv = np.ones(scene.left.shape, bool)
    if budget < 10:
        lv[50:70, 30:60] = False
    runs = {
        k: match(scene.left, scene.right, -16, 20, lv, lv, MatchConfig(kernels=k, memory_budget_mb=budget, **cfg))
        for k in ("numpy", "numba")
    }
    if budget < 10:
        assert max(lvl.strips for lvl in runs["numba"].levels) > 1, "the budget must cut a level into strips"
    for field in ("disparity", "similarity", "occlusion"):
        assert np.array_equal(getattr(runs["numpy"], field), getattr(runs["numba"], field), equal_nan=True), field


def test_no_match_compiles_after_the_warmup():
    """``warmup`` compiles every kernel signature the matches use: afterwards, in a fresh process,
    an NCC match with nodata and the fused default with nodata add none (a request would pay
    seconds of compilation)."""
    import subprocess
    import sys

    code = """
import numpy as np
from service.inference import registry
from service.pipeline.kernels import banded, disparity, fused, sgm, volume, warmup, window
from service.pipeline.matcher import match
from service.pipeline.config import MatchConfig
from service.synthetic import random_dot_scene

warmup()
modules = (sgm, banded, volume, fused, window, disparity)
kernels = [f for m in modules for f in vars(m).values() if hasattr(f, "signatures")]
before = {f.__name__: len(f.signatures) for f in kernels}
scene = random_dot_scene(64, seed=4)
holes = np.ones(scene.left.shape, bool)
holes[5:20, 10:30] = False
match(scene.left, scene.right, -16, 20, holes, holes, config=MatchConfig(kernels="numba"))
cfg = {"model": registry.default_model(), "similarity": "fused", "learned_levels": (0,)}
match(scene.left, scene.right, -16, 20, holes, holes, config=MatchConfig(kernels="numba", **cfg))
after = {f.__name__: len(f.signatures) for f in kernels}
print({k: (before[k], v) for k, v in after.items() if v != before[k]})
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "{}", out.stdout + out.stderr


def test_the_switch(monkeypatch):
    monkeypatch.setenv("DEEPSIM_KERNELS", "numpy")
    assert resolve() == "numpy"
    assert resolve("numba") == "numba"  # the explicit choice wins over the environment
    monkeypatch.delenv("DEEPSIM_KERNELS")
    assert resolve() == "numba"  # numba runs here (the module's skip condition)
    monkeypatch.setenv("DEEPSIM_KERNELS", "fortran")
    with pytest.raises(KernelsError, match="numpy, numba"):
        resolve()
    with pytest.raises(ConfigError, match="kernels"):
        MatchConfig(kernels="fortran")


def test_planning_loads_no_numba():
    """A process that only estimates (the API) counts numba's memory for the workers without
    importing it; with NumPy kernels chosen, the warm-up imports no numba either."""
    import os
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from service.pipeline import memory\n"
        "from service.pipeline.kernels import warmup\n"
        "print(memory.base_mb(None) == memory.BASE_MB + memory.NUMBA_MB, memory.base_mb('numpy') == memory.BASE_MB)\n"
        "print('numba' in sys.modules)\n"
        "import os; os.environ['DEEPSIM_KERNELS'] = 'numpy'\n"
        "print(warmup(), 'numba' in sys.modules)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "DEEPSIM_KERNELS"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert out.stdout.split("\n")[:3] == ["True True", "False", "{} False"], out.stdout + out.stderr
