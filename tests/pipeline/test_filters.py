"""The final filters: the guided weighted median against a per-pixel reference, and what it is
for (a depth jump fattened past its grey edge goes most of the way back; the plain median keeps it)."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from service.pipeline.filters import median, weighted_median


def _reference(d: np.ndarray, g: np.ndarray, r: int, sg: float, sp: float, y: int, x: int) -> float:
    """The weighted median of one pixel, by a loop: sorted values, first reaching half the weight."""
    h, w = d.shape
    vals, wts = [], []
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            yy, xx = y + dy, x + dx
            if 0 <= yy < h and 0 <= xx < w and np.isfinite(d[yy, xx]):
                vals.append(d[yy, xx])
                wts.append(np.exp(-abs(float(g[yy, xx]) - float(g[y, x])) / sg - np.hypot(dy, dx) / sp))
    order = np.argsort(vals, kind="stable")
    cw = np.cumsum(np.asarray(wts, np.float32)[order])
    return float(np.asarray(vals)[order][min(int((cw < 0.5 * cw[-1]).sum()), len(vals) - 1)])


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10**6), r=st.integers(1, 4), h=st.integers(3, 40), w=st.integers(3, 40))
def test_weighted_median_equals_the_per_pixel_reference(seed, r, h, w):
    rng = np.random.default_rng(seed)
    d = (rng.random((h, w)) * 30 - 10).astype(np.float32)
    d[rng.random((h, w)) < 0.15] = np.nan
    g = rng.random((h, w)).astype(np.float32)
    out = weighted_median(d, g, r, 0.05, 3.0, pixels_per_chunk=7 * w)
    assert np.array_equal(np.isnan(out), np.isnan(d)), "NaN stays NaN, nothing else becomes NaN"
    for y, x in zip(*np.nonzero(np.isfinite(d))):
        assert out[y, x] == _reference(d, g, r, 0.05, 3.0, y, x)


def test_a_fattened_jump_goes_back_towards_its_edge():
    g = np.zeros((40, 60), np.float32)
    g[:, 30:] = 0.6  # the foreground's grey edge at x = 30
    d = np.full((40, 60), 5.0, np.float32)
    d[:, 28:] = 20.0  # the foreground's disparity spread 2 px onto the background
    out = weighted_median(d, g, 3, 0.03, 4.0)
    assert (out[:, :29] == 5.0).all() and (out[:, 30:] == 20.0).all(), "at most the pixel beside the edge"
    plain = median(d, 7)
    assert (plain[:, 28:30] == 20.0).all(), "the plain median keeps both fattened columns"
