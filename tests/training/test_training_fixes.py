"""The training fixes of the learned-similarity issue: real depth jumps, a consistent curriculum,
losses over every candidate, left tiles with context, scenes that hold a whole crop."""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the training extra (torch) is not installed")

from training.data.sample import StereoSample  # noqa: E402
from training.data.tiles import crop_tile  # noqa: E402
from training.loop import check_config  # noqa: E402
from training.losses import backbone_loss, infonce, multi_triplet, triplet  # noqa: E402
from training.mining import Stage, check_curriculum, jump_mask, mine, neighbour_disparities  # noqa: E402
from training.sources import build_sources  # noqa: E402

torch.set_num_threads(2)


def _match(d: np.ndarray, margin: int = 0) -> torch.Tensor:
    w = d.shape[-1]
    return torch.from_numpy((np.arange(w, dtype=np.float32) - d + margin).astype(np.float32))


def test_steps_find_real_jumps_and_ignore_slants():
    h, w = 24, 64
    slant = np.broadcast_to(0.4 * np.arange(w, dtype=np.float32), (1, h, w)).copy()  # 0.4 px per px
    step = np.broadcast_to(np.where(np.arange(w) < 32, 0.0, 6.0).astype(np.float32), (1, h, w)).copy()
    # the shipped detector (range over the window > 2 px) calls the whole slant a jump
    hi, lo = neighbour_disparities(_match(slant), 8)
    assert bool(((hi - lo) > 2).all())
    assert not jump_mask(_match(slant), 8).any()
    near = jump_mask(_match(step), 3)[0, 0].numpy()
    # the step lies between columns 31 and 32: both sides marked, dilated by 3
    assert np.array_equal(np.nonzero(near)[0], np.arange(28, 36))
    # unknown disparities never make a jump
    holes = step.copy()
    holes[:, :, 30:34] = np.nan
    assert not jump_mask(_match(holes), 1).any()


def test_steps_weight_only_pixels_near_a_jump():
    b, h, w, margin = 1, 8, 40, 16
    wr = w + 2 * margin
    d = (0.4 * np.arange(w)).astype(np.float32)  # a slant, no jump
    match = np.broadcast_to(np.arange(w, dtype=np.float32) - d + margin, (b, h, w)).copy()
    fl, fr = torch.randn(b, 4, h, w), torch.randn(b, 4, h, wr)
    none = torch.zeros(b, h, w, dtype=torch.bool)
    real = torch.ones(b, h, wr, dtype=torch.bool)
    args = (fl, fr, torch.from_numpy(match), none, real, Stage(0, 1, 4))
    window = mine(*args, boundary=8, boundary_weight=2.0)
    steps = mine(*args, boundary=8, boundary_weight=2.0, jumps="steps")
    assert window.weight is not None and steps.weight is not None
    assert float(window.weight.min()) == 3.0  # every pixel of the slant weighted
    assert torch.equal(steps.weight, torch.ones_like(steps.weight))
    with pytest.raises(ValueError, match="jumps"):
        mine(*args, jumps="edges")


def test_curriculum_refuses_negatives_inside_the_positive_jitter():
    assert check_curriculum([[1, 2, 8], [0, 1, 4, True]])[1] == Stage(0, 1, 4, True)
    for bad in ([[1, 1, 4]], [[0, 4, 2]], [[0, 1]], []):
        with pytest.raises(ValueError):
            check_curriculum(bad)


def _config(**kw) -> dict:
    base = {
        "model": "msaff",
        "tile": [64, 64],
        "margin": 24,
        "steps_per_stage": [2],
        "data": {"warped": 1.0, "pool": 1, "refresh": 0.0},
    }
    return {**base, **kw}


def test_configs_are_checked_before_any_work():
    check_config(_config(loss="infonce", negatives=4, left_context=True, context_rows=4))
    for kw, message in (
        ({"lossy": 1}, "unknown"),
        ({"loss": "hinge"}, "loss must be"),
        ({"loss": "infonce"}, "negatives"),
        ({"context_rows": 3}, "multiple of 8"),
        ({"curriculum": [[1, 1, 4]]}, "b1"),
        ({"curriculum": [[0, 1, 4]], "steps_per_stage": [1, 1]}, "stages"),
    ):
        with pytest.raises(ValueError, match=message):
            check_config(_config(**kw))
    with pytest.raises(ValueError, match="positive_weight"):
        backbone_loss({"positive_weight": 1.0}, None, False)  # type: ignore[arg-type]


def _decoy_samples(all_candidates: bool = True):
    """One-hot right columns; each left pixel equals its match, plus half of the right column
    2 px and half of the one 3 px beyond it (two look-alikes, both breaking a 0.3 margin)."""
    b, h, w, margin = 1, 4, 16, 8
    wr = w + 2 * margin
    match = np.broadcast_to(np.arange(w, dtype=np.float32) + margin, (b, h, w)).copy()
    fr = torch.zeros(b, wr, h, wr)
    fr[:, torch.arange(wr), :, torch.arange(wr)] = 1.0
    fl = torch.zeros(b, wr, h, w)
    cols = torch.arange(w) + margin
    fl[:, cols, :, torch.arange(w)] = 1.0
    fl[:, cols + 2, :, torch.arange(w)] = 0.8
    fl[:, cols + 3, :, torch.arange(w)] = 0.8
    fl.requires_grad_(True)
    none = torch.zeros(b, h, w, dtype=torch.bool)
    real = torch.ones(b, h, wr, dtype=torch.bool)
    s = mine(
        fl,
        fr,
        torch.from_numpy(match),
        none,
        real,
        Stage(0, 2, 3),
        generator=torch.Generator().manual_seed(0),
        negatives=16,
        all_candidates=all_candidates,
    )
    return fl, s


def test_losses_over_all_candidates_train_every_look_alike():
    _, s = _decoy_samples()
    assert s.cands is not None and s.cand_ok is not None and s.cands.shape[1] == 16
    s.cands.retain_grad()
    s.pos.retain_grad()
    s.neg.retain_grad()
    # the candidates 2-3 px beyond the match (half of them) all look alike and break the margin
    violating = (s.cands - s.pos.unsqueeze(1) + 0.3 > 0) & s.cand_ok
    assert int(violating[0, :, 0, 6].sum()) >= 4
    for loss_fn in (lambda s: multi_triplet(s, 0.3, positive_weight=0.5), lambda s: infonce(s, 0.1)):
        s.cands.grad = s.pos.grad = None
        loss_fn(s).backward(retain_graph=True)
        trained = s.cands.grad[0, :, 0, 6] > 0  # pushed down
        assert bool(trained[violating[0, :, 0, 6]].all())
        assert float(s.pos.grad[0, 0, 6]) < 0  # the positive pulled up
    # the paper's triplet trains against the hardest candidate alone (s.neg): one per pixel
    s.cands.grad = s.pos.grad = None
    triplet(s, 0.3).backward()
    assert s.cands.grad is None and float(s.neg.grad[0, 0, 6]) > 0
    assert float(infonce(s, 0.1).detach()) > 0.1
    with pytest.raises(ValueError, match="all_candidates"):
        infonce(_decoy_samples(all_candidates=False)[1], 0.1)


def _scene(h: int = 96, w: int = 200) -> StereoSample:
    """Left pixel values encode their place (row * 1000 + column); the right view is the left
    one 4 px to the left (disparity 4)."""
    left = (np.arange(h)[:, None] * 1000 + np.arange(w)[None, :]).astype(np.float32)
    right = np.roll(left, -4, axis=1)
    disp = np.full((h, w), 4.0, np.float32)
    return StereoSample(left, right, disp, np.zeros((h, w), bool), "test")


def test_left_context_crops_as_wide_as_the_right_and_mines_the_centre():
    s = _scene()
    left, right, match, _, real = crop_tile(s, np.random.default_rng(5), 32, 48, 24, rows=8, left_context=True)
    assert left.shape == right.shape == (32 + 16, 48 + 48)
    assert match.shape == (32, 48) and real.shape == (32, 48 + 48)
    y0, x0 = divmod(int(left[8, 24]), 1000)  # the mined centre's first pixel
    expected = s.left[y0 - 8 : y0 + 40, x0 - 24 : x0 + 72]
    assert np.array_equal(left, expected)  # the context is the image around the centre
    assert np.array_equal(right, s.right[y0 - 8 : y0 + 40, x0 - 24 : x0 + 72])
    # match columns count in the right crop: centre pixel x matches right column x - 4 + 24
    assert np.array_equal(match, np.broadcast_to(np.arange(48, dtype=np.float32) + 20, (32, 48)))
    assert real.all()  # the scene holds the whole crop: no column repeats the image's edge
    plain_left = crop_tile(s, np.random.default_rng(5), 32, 48, 24)[0]
    assert plain_left.shape == (32, 48)


def test_generated_scenes_hold_a_whole_crop():
    rng = np.random.default_rng(0)
    [(_, draw)] = build_sources({"warped": 1.0, "pool": 1}, rng, (64, 64), margin=40, rows=8)
    h, w = draw(rng).shape
    assert h >= 64 + 16 and w >= 64 + 80 + 32


def test_a_run_with_every_fix_lowers_its_loss(tmp_path):
    from training.loop import train

    cfg = _config(
        seed=0,
        threads=2,
        batch=2,
        lr=2e-3,
        lr_factors=[1.0, 1.0, 1.0],
        checkpoint_every=1000,
        keep_every=6,
        loss="infonce",
        temperature=0.1,
        positive_weight=0.5,
        negatives=4,
        boundary_negatives=4,
        boundary_weight=2.0,
        jumps="steps",
        left_context=True,
        context_rows=8,
        device="cpu",
        curriculum=[[0, 1, 4]],
        steps_per_stage=[16],
        data={"aerial": 0.5, "warped": 0.5, "pool": 2, "refresh": 0.0},
    )
    train(cfg, tmp_path / "run", log=lambda *_: None)
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 16
    assert np.mean([r["loss"] for r in rows[-4:]]) < np.mean([r["loss"] for r in rows[:4]])
    assert sorted(p.name for p in (tmp_path / "run").glob("step*.pt")) == ["step12.pt", "step6.pt"]


def test_worker_processes_feed_a_time_boxed_run_that_resumes(tmp_path):
    from training.loop import train

    cfg = _config(seed=1, threads=1, batch=1, workers=1, max_minutes=0.0, steps_per_stage=[50], checkpoint_every=1000)
    lines: list[str] = []
    train(cfg, tmp_path / "run", log=lines.append)
    state = torch.load(tmp_path / "run" / "last.pt", weights_only=False)
    assert state["step"] == 1 and any("max_minutes" in line for line in lines)  # stopped after one step
    train({**cfg, "max_minutes": 10.0, "steps_per_stage": [3]}, tmp_path / "run", log=lines.append)
    assert torch.load(tmp_path / "run" / "last.pt", weights_only=False)["step"] == 3


def test_occlusions_come_from_the_disparity_when_a_folder_has_no_mask():
    from training.data.folder import occlusion_from_disparity

    d = np.full((4, 40), 2.0, np.float32)
    d[:, 20:30] = 8.0  # a foreground block, 6 px closer than the background
    d[1, 5] = np.nan
    occ = occlusion_from_disparity(d)
    # the background just left of the block lands under it in the right view: 6 columns hidden
    assert np.array_equal(np.nonzero(occ[0])[0], np.arange(14, 20))
    assert not occ[1, 5] and np.array_equal(occ[2], occ[0])
    assert not occlusion_from_disparity(np.full((3, 10), 3.0, np.float32)).any()
