"""The fusion classifier's training (``training.fusion.train_classifier``): both learning-rate
schedules learn, an unknown one is refused before anything trains."""

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the training extra (torch) is not installed")

from training.fusion import train_classifier  # noqa: E402

torch.set_num_threads(2)


def _cells(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Cells whose match probability is a soft step of their first two inputs, plus noise inputs."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 5)).astype(np.float32)
    y = (1.0 / (1.0 + np.exp(-4.0 * (x[:, 0] - 0.5 * x[:, 1])))).astype(np.float32)
    return x, y


@pytest.mark.parametrize("schedule", ["step", "cosine"])
def test_classifier_learns_with_either_schedule(schedule):
    """A step budget, not a time one: the test does not depend on how busy the machine is."""
    x, y = _cells(40000, 0)
    model = train_classifier(x, y, hidden=8, minutes=0.0, schedule=schedule, log=lambda *_: None, steps=600)
    xt, yt = _cells(20000, 1)
    with torch.no_grad():
        p = torch.sigmoid(model(torch.from_numpy(np.ascontiguousarray(xt.T)))).numpy()
    assert model.steps == 600
    # the soft targets are matched closely on unseen cells; a constant guess is off by about 0.4
    assert np.abs(p - yt).mean() < 0.05


def test_unknown_schedule_is_refused():
    x, y = _cells(1000, 0)
    with pytest.raises(ValueError, match="schedule"):
        train_classifier(x, y, hidden=4, minutes=0.01, schedule="linear", log=lambda *_: None)


def test_saturation_clips_both_views_through_one_curve():
    from training.data.augment import saturate
    from training.data.sample import StereoSample

    rng = np.random.default_rng(3)
    h, w, shift = 48, 96, 5
    base = rng.uniform(0.0, 1.0, (h, w + shift)).astype(np.float32)
    left, right = base[:, :w], base[:, shift:]  # right(x - 5) = left(x): disparity 5 everywhere
    disp = np.full((h, w), 5.0, np.float32)
    occ = np.zeros((h, w), bool)
    out = saturate(StereoSample(left.copy(), right.copy(), disp, occ), rng, shadows=(0.3, 0.3))
    # the darkest 30% of the left view is exactly 0, and the curve is one function of the grey
    assert abs(float((out.left == 0).mean()) - 0.3) < 0.02
    assert np.array_equal(out.left[:, shift:], out.right[:, : w - shift])
    order = np.argsort(left.ravel())
    assert np.all(np.diff(out.left.ravel()[order]) >= 0)
    assert out.left.min() == 0.0 and out.left.max() <= 1.0 and out.left.dtype == np.float32
    assert out.disparity is disp and out.occluded is occ


def test_saturated_scenes_hold_flat_regions():
    from service.pipeline.matching_cost.fusion.inputs import context_features
    from training.fusion import saturated_scenes

    scenes = saturated_scenes(2, size=(96, 128))
    assert [s.source for s in scenes] == ["aerial", "warped"]
    for s in scenes:
        flat = context_features(s.left)[..., 1] < 1e-3
        assert flat.mean() > 0.02
        assert np.isfinite(s.disparity).any()


def test_steep_scenes_hold_floors_and_keep_to_their_range():
    """Each steep scene has a floor: rows below a horizon whose disparity rises by 0.3 to 1 px a
    row, where the default warped photographs slant 0.1 px a row at most, and its disparities
    stay inside the warping range."""
    from training.fusion import generated_scenes, steep_scenes

    for s in steep_scenes(3, size=(96, 128)):
        d = s.disparity
        assert np.nanmin(d) >= -30.0 and np.nanmax(d) <= 40.0
        rise = np.diff(d, axis=0)
        steep = (rise > 0.25) & (rise < 1.1)  # a floor's rows; depth jumps are larger steps
        assert steep[-20:].mean() > 0.3
    warped = generated_scenes(2, size=(96, 128))[1]
    assert warped.source == "warped"
    flat = np.abs(np.diff(warped.disparity, axis=0))
    assert np.mean((flat > 0.25) & (flat < 1.1)) < 0.01


def test_middlebury_scenes_leave_one_out_but_never_cones():
    from training.fusion import check_middlebury_scenes

    assert check_middlebury_scenes(["tsukuba", "venus"]) == ("tsukuba", "venus")
    assert check_middlebury_scenes([]) == ()
    with pytest.raises(ValueError, match="cones is held out"):
        check_middlebury_scenes(["teddy", "cones"])
    with pytest.raises(ValueError, match="distinct"):
        check_middlebury_scenes(["teddy", "teddy"])
    with pytest.raises(ValueError, match="distinct"):
        check_middlebury_scenes(["art"])


def test_fuse_command_refuses_cones_before_any_work():
    import subprocess
    import sys

    run = subprocess.run(
        [sys.executable, "-m", "training", "fuse", "--middlebury-scenes", "tsukuba", "cones"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 2 and "cones is held out" in run.stderr


def test_fit_checks_its_recipe_before_any_work(tmp_path):
    """An unknown schedule or a held-out scene is refused before the card is even read (the
    folder here holds none), not after minutes of sample collection."""
    from service.pipeline.matching_cost.fusion.spec import FusionSpec
    from training.fusion import fit

    args = ("msaff", tmp_path, FusionSpec(aggregated=(0,)), None, 2, 0.01, 4, 100)
    with pytest.raises(ValueError, match="schedule"):
        fit(*args, schedule="linear")
    with pytest.raises(ValueError, match="cones is held out"):
        fit(*args, middlebury_scenes=("cones",))
    with pytest.raises(ValueError, match="steep must be 0 or more"):
        fit(*args, steep=-1)
    with pytest.raises(ValueError, match="noisy must be 0 or more"):
        fit(*args, noisy=-1)


def test_sample_cache_refuses_another_recipe(tmp_path):
    """A cache is read back only for the recipe it was collected with: other features, scenes or
    pixel counts are refused by name, and a file without a recipe is refused too."""
    from training.fusion import read_cache, write_cache

    recipe = {"features_sha256": "ab", "middlebury_scenes": ["tsukuba", "venus"], "saturated": 6, "pixels": 10}
    x, y = _cells(50, 0)
    path = tmp_path / "samples.npz"
    write_cache(path, x, y, ["middlebury/tsukuba"], recipe, seed=3)
    gx, gy, names, seed = read_cache(path, dict(recipe))
    assert np.array_equal(gx, x) and np.array_equal(gy, y) and names == ["middlebury/tsukuba"] and seed == 3
    with pytest.raises(ValueError, match="saturated: cached 6, asked 0"):
        read_cache(path, {**recipe, "saturated": 0})
    with pytest.raises(ValueError, match="features_sha256"):
        read_cache(path, {**recipe, "features_sha256": "cd"})
    with pytest.raises(ValueError, match="steep: cached None, asked 6"):
        read_cache(path, {**recipe, "steep": 6})
    old = tmp_path / "old.npz"
    np.savez(old, x=x, y=y, names=np.array(["a"]))
    with pytest.raises(ValueError, match="records no sampling recipe"):
        read_cache(old, recipe)


def test_a_step_budget_gives_the_same_classifier_twice():
    """With ``steps`` the budget is the optimiser's steps: two trainings with one seed agree
    (a time budget stops wherever the machine's speed leaves it); fewer cells than a batch still
    train, and a budget of no steps is refused."""
    x, y = _cells(3000, 2)
    a, b = (train_classifier(x, y, hidden=4, minutes=0.0, seed=5, log=lambda *_: None, steps=40) for _ in range(2))
    assert a.steps == b.steps == 40
    for pa, pb in zip(a.parameters(), b.parameters(), strict=True):
        assert torch.equal(pa, pb)
    with pytest.raises(ValueError, match="steps must be positive"):
        train_classifier(x, y, steps=0)


def test_pseudo_labelled_pairs_are_read_and_bad_paths_refused(tmp_path):
    """``fuse --pseudo`` takes label files or folders of them (in name order); a missing path, a
    folder without labels and a pair without a single label are refused before any work."""
    from training.data import pseudo
    from training.data.sample import StereoSample
    from training.fusion import pseudo_pairs

    rng = np.random.default_rng(0)
    grey = rng.random((8, 12), dtype=np.float32)
    labels = np.full((8, 12), np.nan, np.float32)
    labels[2:5, 3:9] = 4.0
    folder = tmp_path / "labels"
    folder.mkdir()
    for name in ("b", "a"):
        pseudo.save(folder / f"{name}.npz", StereoSample(grey, grey, labels, np.zeros((8, 12), bool)))
    single = tmp_path / "c.npz"
    pseudo.save(single, StereoSample(grey, grey, labels, np.zeros((8, 12), bool)))

    pairs = pseudo_pairs([folder, single])
    assert [p.source for p in pairs] == ["pseudo/a", "pseudo/b", "pseudo/c"]
    assert int(np.isfinite(pairs[0].disparity).sum()) == 18 and not pairs[0].occluded.any()

    with pytest.raises(ValueError, match="no pseudo-labelled pair at"):
        pseudo_pairs([tmp_path / "missing"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no pseudo-labelled pair \\(.npz\\) in"):
        pseudo_pairs([tmp_path / "empty"])
    blank = tmp_path / "blank.npz"
    pseudo.save(blank, StereoSample(grey, grey, np.full((8, 12), np.nan, np.float32), np.zeros((8, 12), bool)))
    with pytest.raises(ValueError, match="has no labelled pixel"):
        pseudo_pairs([blank])


def test_members_ship_as_one_mlp_whose_logit_is_their_mean():
    """``members`` MLPs from seeds seed, seed + 1, ... merge into one MLP of members * hidden units a
    layer whose logit equals the mean of the members trained alone (same cells, same seeds), and
    differs from each member's; fewer than one member is refused."""
    x, y = _cells(3000, 2)
    quiet = {"minutes": 0.0, "log": lambda *_: None, "steps": 30}
    merged = train_classifier(x, y, hidden=4, seed=7, members=3, **quiet)
    alone = [train_classifier(x, y, hidden=4, seed=7 + k, **quiet) for k in range(3)]
    assert merged.l1.out_features == merged.l2.out_features == 12 and merged.steps == 90
    probe = torch.from_numpy(np.ascontiguousarray(_cells(500, 3)[0].T))
    with torch.no_grad():
        logits = [m(probe) for m in alone]
        mean = torch.stack(logits).mean(dim=0)
        got = merged(probe)
    torch.testing.assert_close(got, mean, rtol=1e-5, atol=1e-5)
    assert all((got - one).abs().max() > 1e-3 for one in logits)
    with pytest.raises(ValueError, match="members must be 1 or more"):
        train_classifier(x, y, hidden=4, members=0, **quiet)


def test_aggregation_scale_multiplies_the_aggregated_inputs_penalties_and_keeps_their_edge_shape():
    from service.pipeline.matching_cost.fusion.spec import AGGREGATION_PENALTIES
    from service.pipeline.sgm import Penalties
    from training.fusion import aggregation_penalties

    # the shipped cards' and caches' value, written out (not built with the code under test)
    shipped = {"p1": 0.4, "p2": 1.0, "adaptive": True, "alpha": 0.1, "beta": 0.1, "gamma": 0.3}
    assert aggregation_penalties() == AGGREGATION_PENALTIES == shipped
    # times 3: P1 and P2, and the adaptive form's alpha and gamma with P2; beta (its shape) kept
    tripled = {"p1": 1.2, "p2": 3.0, "adaptive": True, "alpha": 0.3, "beta": 0.1, "gamma": 0.9}
    assert aggregation_penalties(3.0) == pytest.approx(tripled)
    assert Penalties(**aggregation_penalties(3.0)).adaptive


def test_noisy_scenes_carry_their_noise_and_the_recipe_records_them_only_when_used():
    """The noisy scenes are the warped photographs of their seed with 2 to 5 grey levels of
    independent noise in each view (Immerkaer's estimate reads it about a quarter low on flat
    blocks, so the bounds are loose), the same on every call; ``noisy`` joins a cache's recipe
    only when used, so the caches drawn before it still match."""
    from service.pipeline.noise import image_noise
    from training.fusion import NOISY_LEVELS, noisy_scenes, sample_recipe

    a, b = noisy_scenes(3, size=(96, 128)), noisy_scenes(3, size=(96, 128))
    for s, t in zip(a, b, strict=True):
        assert np.array_equal(s.left, t.left) and np.array_equal(s.right, t.right)
        assert s.source == "warped" and s.left.dtype == np.float32
        assert 0.0 <= s.left.min() and s.left.max() <= 1.0
        sigma = 255 * image_noise(s.left)
        assert 0.5 * NOISY_LEVELS[0] < sigma < 1.2 * NOISY_LEVELS[1]
        assert not np.array_equal(s.left - s.right, np.zeros_like(s.left))

    class _Card:
        features_sha256 = "ab"

    from service.pipeline.matching_cost.fusion.spec import FusionSpec

    spec = FusionSpec(census=(5,), aggregated=(0, 1), cosine=False)
    plain = sample_recipe(_Card(), spec, None, 2, 10)  # type: ignore[arg-type]
    assert "noisy" not in plain and sample_recipe(_Card(), spec, None, 2, 10, noisy=4)["noisy"] == 4  # type: ignore[arg-type]


def test_fuse_refuses_a_bad_noise_ramp_before_any_work():
    import subprocess
    import sys

    run = subprocess.run(
        [sys.executable, "-m", "training", "fuse", "--noise-adaptive", "0.8", "0.5", "3"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 2 and "--noise-adaptive" in run.stderr and "from < to" in run.stderr


def test_the_recipe_is_checked_first_and_its_command_gives_it_back():
    """``python -m training fuse``'s options are one validated recipe; the command a card records
    is made from it (before 2026-12-25 written out by hand, option by option), and parses back
    into the same recipe."""
    import shlex

    from pydantic import ValidationError

    from training.__main__ import build_parser
    from training.fusion import FuseRecipe

    def parsed(words):
        return FuseRecipe.from_args(build_parser().parse_args(words))

    given = ["fuse", "--middlebury", "", "--scenes", "2", "--steps", "150", "--census", "5", "--bt"]
    given += ["--aggregated", "0", "1", "--without-cosine", "--name", "mine", "--noise-adaptive", "0.5", "0.7", "3"]
    recipe = parsed(given)
    assert recipe.steps == 150 and recipe.census == (5,) and not recipe.cosine and recipe.name == "mine"
    words = shlex.split(recipe.command())
    assert words[:4] == ["python", "-m", "training", "fuse"] and "--without-cosine" in words
    assert parsed(words[3:]) == recipe
    assert recipe.recorded()["aggregated"] == [0, 1] and "middlebury" not in recipe.recorded()
    for bad, field in (
        (["--middlebury-scenes", "cones"], "middlebury_scenes"),
        (["--members", "0"], "members"),
        (["--aggregation-scale", "0"], "aggregation_scale"),
        (["--noise-adaptive", "0.8", "0.5", "2"], "noise_adaptive"),
        (["--name", "mine"], None),  # a named fusion model reads no cosine
    ):
        with pytest.raises(ValidationError) as info:
            parsed(["fuse", *bad])
        assert field is None or info.value.errors()[0]["loc"][0] == field
