"""Checkpoint selection: distances to real depth jumps and bad-1 by band, before and after SGM."""

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the training extra (torch) is not installed")

from service.pipeline.sgm import Penalties  # noqa: E402
from training import models  # noqa: E402
from training.data.sample import StereoSample  # noqa: E402
from training.data.warping import warped_scene  # noqa: E402
from training.selection import checkpoint_cost, disparity_range, jump_distance, score  # noqa: E402


def test_jump_distance_counts_from_real_steps_only():
    w = 40
    step = np.broadcast_to(np.where(np.arange(w) < 20, 0.0, 5.0), (6, w)).astype(np.float32)
    dist = jump_distance(step)
    assert np.array_equal(dist[0, 17:23], [2, 1, 0, 0, 1, 2])
    slant = np.broadcast_to(0.5 * np.arange(w), (6, w)).astype(np.float32)
    assert np.isinf(jump_distance(slant)).all()


def _truth_cost(s: StereoSample, lo: int, hi: int) -> np.ndarray:
    d = np.arange(lo, hi + 1, dtype=np.float32)
    return np.abs(d[None, None, :] - np.nan_to_num(s.disparity)[..., None]).astype(np.float32) / 10


def test_a_perfect_cost_scores_zero_and_a_flat_one_does_not():
    s = warped_scene(np.random.default_rng(4), (64, 96))
    pen = Penalties(0.05, 0.2)
    perfect = score(_truth_cost, [s], pen)
    assert perfect["wta"]["all"] == 0.0 and perfect["sgm"]["all"] <= 1.0
    assert set(perfect["sgm"]) == {"all", "0-3", "3-8", "8-16", "16-"}

    def shifted(s, lo, hi):  # the truth 3 px off everywhere
        return np.roll(_truth_cost(s, lo, hi), 3, axis=2)

    assert score(shifted, [s], pen)["wta"]["all"] > 90.0


def test_a_checkpoints_cosine_fills_the_range_and_marks_cells_outside_the_image():
    s = warped_scene(np.random.default_rng(5), (48, 64))
    lo, hi = disparity_range(s)
    cost = checkpoint_cost(models.create("msaff"))(s, lo, hi)
    assert cost.shape == (48, 64, hi - lo + 1) and cost.dtype == np.float32
    inside = cost < 1e29
    assert inside.mean() > 0.5
    assert ((cost[inside] >= -1e-5) & (cost[inside] <= 1 + 1e-5)).all()
    if hi > 0:  # the left columns under d = hi have no right pixel
        assert not inside[:, : hi - 1, -1].any()
