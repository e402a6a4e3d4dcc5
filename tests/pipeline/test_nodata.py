"""Nodata contracts and bounded bands on satellite-like inputs: ragged nodata borders, isolated
valid pixels along them, a nodata band in the right image only, 16-bit samples."""

import json
import subprocess
import sys

import numpy as np
import pytest
import tifffile
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service.pipeline.config import MatchConfig
from service.pipeline.matcher import match
from service.synthetic import random_dot_scene

GDAL_NODATA = 42113


def satellite_like(size=192, seed=0, isolated=True):
    """A 16-bit pair with ragged left/right nodata borders (0 = nodata), isolated valid pixels
    scattered in the nodata along the left border, and rows 40-49 nodata in the right image only."""
    rng = np.random.default_rng(seed)
    s = random_dot_scene(size, seed=seed, depth=2.0)
    left = (s.left * 3000 + 500).astype(np.uint16)
    right = (s.right * 3000 + 500).astype(np.uint16)
    h, w = left.shape
    edge = (12 + 8 * np.sin(np.arange(h) / 7.0) + rng.integers(0, 5, h)).astype(int)  # ragged border
    lv = np.arange(w)[None, :] >= edge[:, None]
    lv &= np.arange(w)[None, :] < (w - 6 - edge[::-1, None] // 2)
    if isolated:
        ys = rng.integers(0, h, 60)
        xs = rng.integers(0, 6, 60)
        lv[ys, xs] = True  # isolated valid pixels inside the nodata border
    rv = np.roll(lv, -3, axis=1)
    rv[40:50] = False
    left[~lv] = 0
    right[~rv] = 0
    return s, left, right, lv, rv


def _grey(a, valid_a, b, valid_b):
    from service.io.images import normalise_pair

    return normalise_pair(a, b, valid_a, valid_b)


def test_nan_exactly_at_left_nodata_and_bands_bounded():
    s, left, right, lv, rv = satellite_like()
    gl, gr = _grey(left, lv, right, rv)
    trace = []
    r = match(gl, gr, -20, 30, lv, rv, MatchConfig(), trace=trace)
    assert np.array_equal(np.isnan(r.disparity), ~lv)
    assert r.occlusion[40:50][lv[40:50]].all()  # no right pixel: occluded, yet a value is given
    # isolated pixels take their nearest neighbour's interval: no level's widest band reaches the
    # full range because of them
    *_, lv2, rv2 = satellite_like(isolated=False)
    trace2 = []
    g2l, g2r = _grey(left, lv2, right, rv2)
    r2 = match(g2l, g2r, -20, 30, lv2, rv2, MatchConfig(), trace=trace2)
    for lvl, lvl2 in zip(r.levels[1:], r2.levels[1:]):
        assert lvl.widest_band <= lvl2.widest_band + 8, (lvl, lvl2)
        assert lvl.capped_pixels == 0
    ok = lv & ~r.occlusion.astype(bool)
    assert (np.abs(r.disparity - s.disparity)[ok] > 1).mean() < 0.05


def test_the_band_cap_narrows_and_counts():
    s, left, right, lv, rv = satellite_like(isolated=False)
    gl, gr = _grey(left, lv, right, rv)
    trace = []
    r = match(gl, gr, -20, 30, lv, rv, MatchConfig(max_band=12), trace=trace)
    for t, lvl in zip(trace, r.levels):
        width = np.where(t["valid"], t["hi"] - t["lo"] + 1, 0)
        assert width.max() <= 12 and lvl.widest_band <= 12
    assert sum(lvl.capped_pixels for lvl in r.levels) > 0
    assert np.array_equal(np.isnan(r.disparity), ~lv)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), holes=st.integers(0, 12), band_rows=st.integers(0, 20))
def test_nan_only_at_nodata_for_random_masks(seed, holes, band_rows):
    rng = np.random.default_rng(seed)
    s = random_dot_scene(64, seed=seed % 7)
    lv = np.ones((64, 64), bool)
    rv = np.ones((64, 64), bool)
    for _ in range(holes):  # rectangles of nodata in either image
        y, x = rng.integers(0, 60, 2)
        hh, ww = rng.integers(1, 20, 2)
        (lv if rng.random() < 0.5 else rv)[y : y + hh, x : x + ww] = False
    if band_rows:
        y = int(rng.integers(0, 64 - band_rows))
        rv[y : y + band_rows] = False
    if not lv.any() or not rv.any():
        return
    trace = []
    r = match(s.left, s.right, -12, 16, lv, rv, MatchConfig(max_band=24), trace=trace)
    assert np.array_equal(np.isnan(r.disparity), ~lv)
    assert all(np.where(t["valid"], t["hi"] - t["lo"] + 1, 0).max() <= 24 for t in trace)
    assert ((r.similarity >= 0) & (r.similarity <= 1)).all()
    # strips do not change results: a budget of a few 16-row strips per level, the masks exactly
    # and the disparities to float rounding (1-ulp differences seen on an AVX2-only AMD EPYC)
    small = match(s.left, s.right, -12, 16, lv, rv, MatchConfig(max_band=24, memory_budget_mb=0.4))
    assert _strips(small) > 1
    _same(r, small, atol=1e-5)


def _same(a, b, atol: float = 0.0) -> None:
    """The same outputs: bit for bit, or with ``atol`` the masks exactly and the float maps to
    within ``atol`` (NaN where the other is NaN)."""
    for name in ("disparity", "similarity", "occlusion", "mismatch"):
        x, y = getattr(a, name), getattr(b, name)
        if atol and np.issubdtype(np.asarray(x).dtype, np.floating):
            np.testing.assert_allclose(x, y, rtol=0, atol=atol, equal_nan=True, err_msg=name)
        else:
            np.testing.assert_array_equal(x, y, err_msg=name)


def _strips(result) -> int:
    return max(lvl.strips for lvl in result.levels)


@pytest.mark.parametrize("budget, share, on_disk", [(2, 0.0, True), (5, 1.0, False)])
def test_strips_do_not_change_results(budget, share, on_disk, tmp_path, monkeypatch):
    """A budget that cuts the levels into row strips gives the outputs of one strip per level,
    bit for bit: SGM's vertical paths enter each strip with the state of the row before it, the
    upward ones from a first upward pass (its states in memory or on disk, removed after), and
    the strips read the cost blocks that pass computed, or compute those it could not keep."""
    import tempfile

    from service.pipeline import level, seams

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    monkeypatch.setattr(seams, "SEAM_SHARE", share)  # every state on disk, or all in memory
    written = []
    real_save = np.save
    monkeypatch.setattr(np, "save", lambda path, a: (written.append(path), real_save(path, a)))
    s, left, right, lv, rv = satellite_like(isolated=True)
    gl, gr = _grey(left, lv, right, rv)
    whole = match(gl, gr, -20, 30, lv, rv, MatchConfig(memory_budget_mb=1024))
    # on disk: the upward states and the cost blocks; in memory: the states, and the cost
    # blocks computed again (no disk for them)
    cache = 8192 if on_disk else 0
    computed = []
    real_cost_blocks = level.cost_blocks
    monkeypatch.setattr(
        level,
        "cost_blocks",
        lambda view, rows, t: (computed.append(rows.stop - rows.start), real_cost_blocks(view, rows, t))[1],
    )
    parts = match(gl, gr, -20, 30, lv, rv, MatchConfig(memory_budget_mb=budget, cost_cache_mb=cache))
    assert _strips(whole) == 1 and _strips(parts) > 2
    _same(whole, parts)
    # each view's rows computed once per level where every block was kept, more where not
    once = 2 * sum(lvl.shape[0] for lvl in parts.levels)
    assert (sum(computed) == once) if on_disk else (sum(computed) > once)
    assert bool(written) == on_disk and not list(tmp_path.iterdir())


@pytest.mark.parametrize("budget, share, on_disk", [(0.6, 0.0, True), (4.0, 1.0, False)])
def test_strips_do_not_change_the_fused_similarity(budget, share, on_disk, tmp_path, monkeypatch):
    """The fused cost's SGM-aggregated inputs cross the strips as the matcher's SGM does
    (its paths' states from a downward and an upward scan ahead, in memory or on disk), and its
    winner-range inputs read the rows beyond each strip: the outputs are those of one strip, to
    float rounding (a few cells differ by 1 ulp on an AVX2-only AMD EPYC; kernels that round by
    the number of rows in a call are the likely cause, not traced)."""
    import tempfile

    from service.pipeline import seams

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    monkeypatch.setattr(seams, "SEAM_SHARE", share)
    written = []
    real_save = np.save
    monkeypatch.setattr(np, "save", lambda path, a: (written.append(path), real_save(path, a)))
    s, left, right, lv, rv = satellite_like(size=128, isolated=True)
    gl, gr = _grey(left, lv, right, rv)
    cfg = {"model": "fusion", "similarity": "fused", "learned_levels": (0,)}
    whole = match(gl, gr, -20, 30, lv, rv, MatchConfig(memory_budget_mb=1024, **cfg))
    # the cost blocks on disk, or those beyond the share computed again; 4 MB keeps the shipped
    # classifier's two aggregated volumes' seams in memory, in more than two strips
    cache = 8192 if on_disk else 0
    parts = match(gl, gr, -20, 30, lv, rv, MatchConfig(memory_budget_mb=budget, cost_cache_mb=cache, **cfg))
    assert _strips(whole) == 1 and parts.levels[-1].strips > 2
    _same(whole, parts, atol=1e-5)
    assert bool(written) == on_disk and not list(tmp_path.iterdir())


def test_strips_do_not_change_a_wide_winner_range(monkeypatch):
    """With a 25 px winner-range window (``FusionSpec.range_window``) each strip's inputs read
    12 rows beyond it: still the outputs of one strip."""
    import dataclasses

    from service.pipeline.matching_cost.fusion.spec import FusionSpec

    real = FusionSpec.from_card.__func__
    monkeypatch.setattr(
        FusionSpec, "from_card", classmethod(lambda cls, card: dataclasses.replace(real(cls, card), range_window=25))
    )
    s, left, right, lv, rv = satellite_like(size=128, isolated=True)
    gl, gr = _grey(left, lv, right, rv)
    cfg = {"model": "fusion", "similarity": "fused", "learned_levels": (0,)}
    whole = match(gl, gr, -20, 30, lv, rv, MatchConfig(memory_budget_mb=1024, **cfg))
    parts = match(gl, gr, -20, 30, lv, rv, MatchConfig(memory_budget_mb=3.0, cost_cache_mb=0, **cfg))
    assert _strips(whole) == 1 and parts.levels[-1].strips > 2
    _same(whole, parts)
    # the window changes the inputs, so the result differs from the shipped 9 px one
    monkeypatch.undo()
    shipped = match(gl, gr, -20, 30, lv, rv, MatchConfig(memory_budget_mb=1024, **cfg))
    assert not np.array_equal(np.nan_to_num(shipped.disparity), np.nan_to_num(whole.disparity))


def test_seam_store_reads_each_state_as_often_as_it_was_put(tmp_path, monkeypatch):
    """States go to disk beyond the store's share of the budget, come back unchanged as often
    as they were put for, and nothing is left once read or closed."""
    import tempfile

    from service.pipeline.seams import SEAM_SHARE, SpillStore
    from service.pipeline.sgm import PathState

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    a = PathState(np.arange(24, dtype=np.float32).reshape(2, 3, 4), 5)
    b = PathState(-np.ones((2, 3, 4), np.float32), -7)
    store = SpillStore(a.values.nbytes / SEAM_SHARE)  # room for one state in memory
    store.put((0, 1, 9), a, reads=2)
    store.put((0, -1, 9), b)
    assert list(tmp_path.iterdir())  # b went to disk
    for _ in range(2):
        got = store.pop((0, 1, 9))
        assert got is not None and got.offset == 5 and np.array_equal(got.values, a.values)
    assert store.pop((0, 1, 9)) is None and store.held == 0
    got = store.pop((0, -1, 9))
    assert got is not None and got.offset == -7 and np.array_equal(got.values, b.values)
    assert (0, -1, 9) not in store
    store.close()
    assert not list(tmp_path.iterdir())


def test_folders_of_dead_matches_are_removed(tmp_path):
    """A match killed before closing its stores leaves their folder; the next match on the host
    removes it, and leaves those of live processes and of other hosts."""
    import os
    import socket

    from service.pipeline import seams

    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    host = socket.gethostname()
    dead = tmp_path / f"{seams.FOLDER_PREFIX}{host}-{gone.pid}-abc123"
    live = tmp_path / f"{seams.FOLDER_PREFIX}{host}-{os.getpid()}-def456"
    other = tmp_path / f"{seams.FOLDER_PREFIX}{host}-x-{gone.pid}-ghi789"
    for folder in (dead, live, other):
        folder.mkdir()
        np.save(folder / "0.npy", np.zeros(4, np.float32))
    assert seams.remove_stale_folders(str(tmp_path)) == 1
    assert not dead.exists() and live.exists() and other.exists()


def _estimate_and_peak(tmp_path, size: int, options: list[str]) -> tuple[dict, float, np.ndarray]:
    """``deepsim match --estimate`` and the peak RSS (MiB) of the match itself, in child
    processes, on a satellite-like pair of ``size``; with the pair's left validity."""
    s, left, right, lv, rv = satellite_like(size=size)
    for name, img in (("left", left), ("right", right)):
        tifffile.imwrite(tmp_path / f"{name}.tif", img, extratags=[(GDAL_NODATA, "s", 0, "0", True)])
    args = ["match", str(tmp_path / "left.tif"), str(tmp_path / "right.tif"), "--disp-min", "-48", "--disp-max", "48"]
    args += options
    est = subprocess.run([sys.executable, "-m", "service.cli", *args, "--estimate"], capture_output=True, text=True)
    assert est.returncode == 0, est.stderr
    wrapper = (  # VmHWM: this process's own peak (ru_maxrss would keep the forking parent's)
        "from service.cli import main; import sys; rc = main(sys.argv[1:]);"
        "print(next(l.split()[1] for l in open('/proc/self/status') if l.startswith('VmHWM')));"
        "sys.exit(rc)"
    )
    run = subprocess.run(
        [sys.executable, "-c", wrapper, *args, "--out", str(tmp_path / "o"), "--quiet"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, run.stderr
    return json.loads(est.stdout), int(run.stdout.split()[-1]) / 1024, lv


def test_the_estimate_is_within_a_quarter_of_the_measured_peak(tmp_path):
    estimate, peak_mb, lv = _estimate_and_peak(tmp_path, 768, ["--model", "ncc", "--memory-mb", "128"])
    assert abs(estimate["peak_memory_mb"] - peak_mb) <= 0.25 * peak_mb, (estimate, peak_mb)
    # the budget bounds the strip work: the peak stays under the fixed and whole-image parts plus it
    from service.pipeline import memory

    bound = memory.base_mb(None) + memory.WHOLE_BYTES_PER_PIXEL * 768 * 768 / 2**20 + 128 + 64
    assert peak_mb < bound, (peak_mb, bound)
    d = tifffile.imread(tmp_path / "o" / "disparity.tif")
    assert np.array_equal(np.isnan(d), ~lv)


def test_the_default_pipelines_estimate_is_never_under_its_peak(tmp_path):
    """The default (the card's: fused at full resolution) is estimated on the safe side: the
    fused cost's declared bytes per cell overcount what it holds (docs/pipeline.md, "Memory model"), so the
    estimate is above the peak: 1.4 times it on 2026-12-25 (1.33 at 1024^2, ``python -m
    benchmarks.memory_large --sizes 1024 --model fusion --learned-levels 0 --memory-mb 64
    --nodata``), 1.1 to 1.3 times it since a strip's freed blocks are kept for its next ones
    (``service.core.allocator``). Before that day this test accepted anything up to twice the peak."""
    estimate, peak_mb, _ = _estimate_and_peak(tmp_path, 768, ["--memory-mb", "128"])
    assert peak_mb <= estimate["peak_memory_mb"] < 1.6 * peak_mb, (estimate, peak_mb)


def test_the_estimate_counts_the_inference_of_whole_level_features(tmp_path):
    """A learned level of at most 1024 px a side infers its features whole before any strip:
    with a small budget that inference is the peak, and the estimate counts it."""
    options = ["--model", "msaff", "--similarity", "cosine", "--learned-levels", "0", "--memory-mb", "32"]
    estimate, peak_mb, _ = _estimate_and_peak(tmp_path, 768, options)
    assert abs(estimate["peak_memory_mb"] - peak_mb) <= 0.25 * peak_mb, (estimate, peak_mb)


@pytest.mark.parametrize("budget", [0, -1])
def test_a_budget_must_be_positive(budget):
    from service.pipeline.config import ConfigError

    with pytest.raises(ConfigError, match="memory_budget_mb"):
        MatchConfig(memory_budget_mb=budget)
