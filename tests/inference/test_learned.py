"""Learned similarity in the pipeline: shipped models, tiled features, cosine and MLP costs."""

import json

import numpy as np
import pytest

from service.cli import main
from service.inference import registry
from service.inference.features import TiledFeatures
from service.inference.registry import ModelError
from service.pipeline.config import MatchConfig
from service.pipeline.matcher import match
from service.pipeline.matching_cost.learned import LearnedCost
from service.pipeline.volume import INVALID_THRESHOLD
from tests.helpers import corrupted_models


@pytest.fixture(scope="module")
def card():
    return registry.get("msaff")


def _texture(h, w, seed=0):
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(seed)
    return np.clip(0.5 + 0.2 * gaussian_filter(rng.standard_normal((h, w)), 1.2) / 0.25, 0, 1).astype(np.float32)


def test_shipped_model_loads_and_verifies(card):
    assert card.features.is_file() and card.mlp is not None and card.int8 is not None
    assert set(card.sha256) == {
        card.features.name,
        card.mlp.name,
        card.int8.name,
        card.mlp_embed.name,
        card.mlp_head.name,
    }
    assert card.metadata["architecture"] == card.architecture
    assert card.features_for("int8") == card.int8 and card.features_for("fp32") == card.features
    # its fused similarity moved to a model of its own, which ships the classifier and no network
    assert card.fusion is None and card.moved == {"fused": "fusion"} and card.similarities == ["cosine", "mlp"]
    fusion = registry.get("fusion")
    assert fusion.features is None and set(fusion.sha256) == {fusion.fusion.name} == {"fusion.onnx"}
    assert fusion.similarities == ["fused"] and fusion.precisions == ["fp32"]
    with pytest.raises(ModelError, match="runs no feature network"):
        fusion.features_for("fp32")


def test_int8_features_agree_with_fp32(card, middlebury_root):
    """The quantised graph, on a real image it was not calibrated on: near-identical unit features."""
    from service.inference import sessions
    from training.data import middlebury

    cones = middlebury.load(str(middlebury_root), "cones").left[:200, :256]
    x = ((cones - card.metadata["input_mean"]) / card.metadata["input_std"])[None, None].astype(np.float32)
    f32, i8 = (sessions.get_session(p, 2) for p in (card.features, card.int8))
    a = sessions.run(f32, {f32.get_inputs()[0].name: x})[0]
    b = sessions.run(i8, {i8.get_inputs()[0].name: x})[0]
    cos = (a * b).sum(1)
    assert float(cos.mean()) > 0.99 and float(np.percentile(cos, 1)) > 0.95


def test_int8_pipeline_matches_like_fp32(tmp_path):
    """--precision int8 through the command line: its accuracy against the truth is that of fp32."""
    import imagecodecs
    import tifffile

    from service.cli import main
    from service.synthetic import random_dot_scene

    s = random_dot_scene(128, seed=4)
    left, right = s.as_uint(8)
    imagecodecs.imwrite(str(tmp_path / "l.png"), left)
    imagecodecs.imwrite(str(tmp_path / "r.png"), right)
    out = {}
    for precision in ("fp32", "int8"):
        rc = main(
            [
                "match",
                str(tmp_path / "l.png"),
                str(tmp_path / "r.png"),
                "--out",
                str(tmp_path / precision),
                "--model",
                "msaff",
                "--similarity",
                "cosine",
                "--precision",
                precision,
                "--disp-min",
                "-12",
                "--disp-max",
                "16",
                "--quiet",
            ]
        )
        assert rc == 0
        out[precision] = tifffile.imread(tmp_path / precision / "disparity.tif")
    meta = json.loads((tmp_path / "int8" / "metadata.json").read_text())
    assert meta["model"]["precision"] == "int8" and "features" in meta["timings_s"]
    ok = ~s.occluded

    def d1(d):
        return 100.0 * float((np.abs(d - s.disparity)[ok] > 1).mean())

    assert abs(d1(out["int8"]) - d1(out["fp32"])) < 1.0, (d1(out["int8"]), d1(out["fp32"]))
    assert d1(out["fp32"]) < 3.0 and d1(out["int8"]) < 3.0, (d1(out["int8"]), d1(out["fp32"]))  # both match


@pytest.mark.parametrize("model, graph", [("msaff", "features"), ("msaff", "int8"), ("fusion", "fusion")])
def test_checksum_mismatch_is_refused(tmp_path, model, graph):
    card = registry.get(model)
    name = getattr(card, graph).name
    bad = corrupted_models(registry.models_dir(), tmp_path / "models", name)
    with pytest.raises(ModelError, match=f"{name} does not match the SHA-256"):
        registry.get(card.name, bad)


def test_a_default_similarity_the_card_does_not_ship_is_refused_on_loading(card, tmp_path):
    """The shipped card's defaults name what it ships; a card whose default_similarity is not
    among its similarities is refused when the models are read, naming the card."""
    import shutil

    fusion = registry.get("fusion")
    assert fusion.default_similarity in fusion.similarities
    assert registry.default_model() == fusion.name and fusion.default_learned_levels == (0,)
    # msaff's default similarity is the one that moved: its old spelling still names the default
    assert card.default_similarity in card.moved and card.default_learned_levels == (0,)
    dest = tmp_path / "models"
    shutil.copytree(card.features.parent, dest)
    doc = json.loads((dest / "msaff.card.json").read_text())
    doc["default_similarity"] = "census"
    (dest / "msaff.card.json").write_text(json.dumps(doc))
    with pytest.raises(ModelError, match=r"msaff.card.json: default_similarity 'census' is not a similarity it ships"):
        registry.get(card.name, dest)


def test_unknown_model_is_refused():
    with pytest.raises(ModelError, match="unknown model 'nope'; available: ncc"):
        registry.get("nope")


def test_tiled_features_equal_whole_image_away_from_the_border(card):
    img = _texture(232, 272)
    whole = TiledFeatures(card.features, 0.4346, 0.1949, multiple=card.multiple, whole_limit=10_000)(img, slice(0, 232))
    tiled = TiledFeatures(card.features, 0.4346, 0.1949, core=64, margin=96, multiple=card.multiple, whole_limit=0)
    part = tiled(img, slice(90, 150))
    b = 96
    diff = np.abs(part[:, b:-b] - whole[90:150, b:-b]).max()
    print(f"max |tiled - whole| away from the border: {diff:.2e}")
    assert diff < 5e-4  # tiles are cached in float16: unit vectors, error under 3e-4


def _prepared(card, similarity, h=48, w=64, seed=1):
    left = _texture(h, w, seed)
    right = np.roll(left, -3, axis=1)
    cost = LearnedCost(card, similarity)
    ok = np.ones((h, w), bool)
    cost.prepare(left, right, ok, ok)
    rng = np.random.default_rng(seed)
    lo = rng.integers(-6, 4, (h, w)).astype(np.int32)
    hi = (lo + rng.integers(0, 8, (h, w))).astype(np.int32)
    return cost, left, right, lo, hi


def test_cosine_cost_matches_slow_reference(card):
    cost, left, right, lo, hi = _prepared(card, "cosine")
    vol = cost.volume(slice(0, 48), lo, hi)
    fl, fr = cost._strip_features(slice(0, 48))
    h, w, k = vol.shape
    checked = 0
    for y in range(0, h, 5):
        for x in range(w):
            for j in range(k):
                d = int(vol.offset[y, x]) + j
                c = vol.cost[y, x, j]
                if d > hi[y, x] or not (0 <= x - d < w):
                    assert c >= INVALID_THRESHOLD
                    continue
                ref = (1 - float(np.dot(fl[y, x], fr[y, x - d]))) / 2
                assert c == pytest.approx(ref, abs=1e-5)
                checked += 1
    assert checked > 500


def test_mlp_cost_matches_slow_reference(card):
    from service.inference import sessions

    _, left, right, lo, hi = _prepared(card, "mlp", h=16, w=40)
    cost = LearnedCost(card, "mlp", mlp_split=True)
    cost.prepare(left, right, np.ones(left.shape, bool), np.ones(left.shape, bool))
    assert cost.split, "the shipped card carries the split MLP: first layer once per pixel"
    vol = cost.volume(slice(0, 16), lo, hi)
    fl, fr = cost._strip_features(slice(0, 16))
    sess = sessions.get_session(card.mlp)
    h, w, k = vol.shape
    for y in range(0, h, 3):
        for x in range(0, w, 3):
            for j in range(k):
                d = int(vol.offset[y, x]) + j
                if d > hi[y, x] or not (0 <= x - d < w):
                    continue
                pair = np.concatenate([fl[y, x], fr[y, x - d]])[None].astype(np.float32)
                ref = 1 - 1 / (1 + np.exp(-sess.run(None, {"pairs": pair})[0][0]))
                assert vol.cost[y, x, j] == pytest.approx(ref, abs=1e-5)
    import dataclasses

    whole = LearnedCost(dataclasses.replace(card, mlp_embed=None, mlp_head=None), "mlp", mlp_split=True)
    whole.prepare(left, right, np.ones(left.shape, bool), np.ones(left.shape, bool))
    assert not whole.split
    np.testing.assert_allclose(whole.volume(slice(0, 16), lo, hi).cost, vol.cost, atol=1e-5)


def test_right_view_reuses_the_left_features(card):
    cost, left, right, lo, hi = _prepared(card, "cosine")
    mirrored = cost.mirror()
    ok = np.ones(left.shape, bool)
    mirrored.prepare(right[:, ::-1].copy(), left[:, ::-1].copy(), ok, ok)
    fl, fr = cost._strip_features(slice(0, 48))
    ml, mr = mirrored._strip_features(slice(0, 48))
    np.testing.assert_array_equal(ml, fr[:, ::-1])
    np.testing.assert_array_equal(mr, fl[:, ::-1])


@pytest.mark.parametrize("split", [False, True])
def test_the_mirrored_mlp_cost_keeps_the_left_image_first(card, split):
    """The right view's cell (x, d) is the left view's cell (x + d, d): the same pair of pixels,
    so the same MLP cost, although the MLP is not symmetric in its two inputs."""
    _, left, right, lo, hi = _prepared(card, "mlp", h=16, w=40)
    ok = np.ones(left.shape, bool)
    cost = LearnedCost(card, "mlp", mlp_split=split)
    cost.prepare(left, right, ok, ok)
    mirrored = cost.mirror()
    mirrored.prepare(right[:, ::-1].copy(), left[:, ::-1].copy(), ok, ok)
    h, w = left.shape
    d_lo, d_hi = int(lo.min()), int(hi.max())
    full_lo, full_hi = np.full((h, w), d_lo, np.int32), np.full((h, w), d_hi, np.int32)
    vl = cost.volume(slice(0, h), full_lo, full_hi).cost
    vr = mirrored.volume(slice(0, h), full_lo, full_hi).cost[:, ::-1]  # back to image columns
    checked = 0
    for k, d in enumerate(range(d_lo, d_hi + 1)):
        for xr in range(w):
            xl = xr + d  # the right pixel xr matches left pixel xr + d
            if 0 <= xl < w and vl[0, xl, k] < 1e29 and vr[0, xr, k] < 1e29:
                assert vr[0, xr, k] == pytest.approx(vl[0, xl, k], abs=1e-5)
                checked += 1
    assert checked > 100


def test_learned_pipeline_recovers_a_synthetic_aerial_pair(card):
    """The shipped model on a generated aerial pair (seed 2024, not in any training run): D1 under 5%
    on non-occluded pixels (4.54% with the shipped weights and card penalties) and most
    occlusions marked."""
    from training.data.procedural import AerialSceneConfig, aerial_scene

    s = aerial_scene(np.random.default_rng(2024), AerialSceneConfig(size=(192, 256)))
    dmin, dmax = int(np.floor(np.nanmin(s.disparity))) - 4, int(np.ceil(np.nanmax(s.disparity))) + 4
    r = match(s.left, s.right, dmin, dmax, config=MatchConfig(model=card.name))
    assert [lv.matcher for lv in r.levels][-1] == card.name
    ok = ~s.occluded
    d1 = float((np.abs(r.disparity - s.disparity)[ok] > 1).mean())
    occ = r.occlusion.astype(bool)
    recall = (occ & s.occluded).sum() / max(1, s.occluded.sum())
    print(f"learned pipeline on a synthetic aerial pair: D1 {100 * d1:.2f}%, occlusion recall {100 * recall:.1f}%")
    assert d1 < 0.05
    assert recall > 0.5


def test_cli_learned_model(card, tmp_path, capsys):
    import imagecodecs

    left = (_texture(64, 96) * 255).astype(np.uint8)
    right = np.roll(left, -4, axis=1)
    imagecodecs.imwrite(str(tmp_path / "l.png"), left)
    imagecodecs.imwrite(str(tmp_path / "r.png"), right)
    rc = main(
        [
            "match",
            str(tmp_path / "l.png"),
            str(tmp_path / "r.png"),
            "--out",
            str(tmp_path / "o"),
            "--disp-min",
            "-8",
            "--disp-max",
            "8",
            "--model",
            card.name,
            "--similarity",
            "cosine",
            "--quiet",
        ]
    )
    assert rc == 0, capsys.readouterr().err
    import json

    meta = json.loads((tmp_path / "o" / "metadata.json").read_text())
    assert meta["model"]["sha256"] == card.sha256
    assert meta["model"]["runs"] == {"costs": ["cosine"], "networks": ["msaff.onnx (features)"]}
    import tifffile

    # right = left shifted 4 px to the left: left x matches right x - 4, so d = 4 (the rolled-in
    # columns at the right edge and the first 4 columns, which have no match, aside)
    d = tifffile.imread(tmp_path / "o" / "disparity.tif")[:, 8:-12]
    assert (np.abs(d - 4.0) <= 0.5).mean() > 0.95, np.nanmedian(d)
    rc = main(
        [
            "match",
            str(tmp_path / "l.png"),
            str(tmp_path / "r.png"),
            "--out",
            str(tmp_path / "o"),
            "--model",
            "nope",
            "--quiet",
        ]
    )
    assert rc == 2 and "unknown model 'nope'" in capsys.readouterr().err


def test_tile_rows_are_computed_once_across_strips(card, monkeypatch):
    """Row strips moving down a large level reuse the cached tile rows: no tile runs twice."""
    from service.inference import features, sessions

    img = _texture(200, 160, seed=5)
    calls = []
    real_run = sessions.run
    monkeypatch.setattr(features.sessions, "run", lambda s, feeds: calls.append(1) or real_run(s, feeds))
    tiled = TiledFeatures(card.features, 0.4346, 0.1949, core=64, margin=96, multiple=card.multiple, whole_limit=0)
    parts = [tiled(img, slice(a, b)) for a, b in ((0, 50), (40, 110), (100, 200))]
    assert len(calls) == 4 * 3  # 4 tile rows (64 px cores over 200 rows) x 3 tiles across 160 columns
    fresh = TiledFeatures(card.features, 0.4346, 0.1949, core=64, margin=96, multiple=card.multiple, whole_limit=0)
    whole = fresh(img, slice(0, 200))
    np.testing.assert_array_equal(parts[1], whole[40:110])
    np.testing.assert_array_equal(parts[2], whole[100:200])


def test_learned_similarity_marks_occlusions_the_lr_check_misses():
    """The calibrated threshold finds more of the true occlusions than the left-right check alone,
    on a generated aerial scene outside the calibration set."""
    from training.data.procedural import AerialSceneConfig, aerial_scene

    s = aerial_scene(np.random.default_rng(4242), AerialSceneConfig(size=(192, 256)))
    lo, hi = int(np.nanmin(s.disparity)) - 2, int(np.nanmax(s.disparity)) + 2
    known = np.isfinite(s.disparity)
    truth = s.occluded & known
    found = {}
    for tau in (0.0, MatchConfig().learned_occlusion_similarity):
        occ = match(
            s.left, s.right, lo, hi, config=MatchConfig(model="msaff", learned_occlusion_similarity=tau)
        ).occlusion
        found[tau] = (int((occ & truth).sum()), int((occ & known).sum()))
    (tp0, n0), (tp1, n1) = found.values()
    # the threshold can only add flags: most of those it adds must be true occlusions, and they
    # must be a real share of the occlusions the left-right check missed
    added, added_true = n1 - n0, tp1 - tp0
    assert added > 0 and added_true / added > 0.5, found
    assert added_true >= 0.05 * (int(truth.sum()) - tp0), found
    assert tp1 / max(1, n1) > 0.5, found


def test_learned_levels_are_configurable(tmp_path):
    """--learned-levels picks which pyramid levels use the network; metadata records each level's matcher."""
    import imagecodecs

    from service.synthetic import random_dot_scene

    left, right = random_dot_scene(128, seed=6).as_uint(8)
    imagecodecs.imwrite(str(tmp_path / "l.png"), left)
    imagecodecs.imwrite(str(tmp_path / "r.png"), right)
    base = [
        "match",
        str(tmp_path / "l.png"),
        str(tmp_path / "r.png"),
        "--model",
        "msaff",
        "--similarity",
        "cosine",
        "--levels",
        "3",
        "--disp-min",
        "-12",
        "--disp-max",
        "16",
        "--quiet",
    ]
    assert main([*base, "--out", str(tmp_path / "a"), "--learned-levels", "1"]) == 0
    meta = json.loads((tmp_path / "a" / "metadata.json").read_text())
    matchers = {lv["index"]: lv["matcher"] for lv in meta["levels"]}
    assert matchers == {2: "ncc", 1: "msaff", 0: "ncc"}, matchers
    assert meta["parameters"]["learned_levels"] == [1]
    assert main([*base, "--out", str(tmp_path / "b"), "--learned-levels", "x"]) == 2


def test_learned_levels_use_the_penalties_tuned_in_the_card(tmp_path, monkeypatch):
    """The card's sgm entry sets the learned levels' penalties (recorded per level in the result),
    NCC levels keep the configured ones, a request's own learned_penalties win, a similarity the
    card has not tuned falls back to the untuned default, and a malformed entry is refused."""
    import dataclasses
    import shutil

    from service.pipeline.config import UNTUNED_LEARNED_PENALTIES
    from service.pipeline.sgm import Penalties
    from service.synthetic import random_dot_scene

    src = registry.models_dir()
    dest = tmp_path / "models"
    shutil.copytree(src, dest)
    card_path = dest / "msaff.card.json"
    card = json.loads(card_path.read_text())
    # an edge shape unlike the NCC one (alpha 0.05 P2, beta 0.05, gamma 0.1 P2)
    tuned = {"p1": 0.77, "p2": 1.9, "adaptive": True, "alpha": 0.095, "beta": 0.05, "gamma": 0.19}
    card["sgm"] = {"cosine": {"penalties": tuned, "tuned_on": ["tsukuba"]}}
    card_path.write_text(json.dumps(card))
    monkeypatch.setenv("DEEPSIM_MODELS_DIR", str(dest))
    s = random_dot_scene(96, seed=4)
    base = MatchConfig(model="msaff", levels=3, learned_levels=(0,))

    def used(config):
        r = match(s.left, s.right, -8, 8, config=config)
        return {lv.index: lv.penalties for lv in r.levels}

    by_level = used(base)
    assert by_level[0] == dataclasses.asdict(Penalties(**tuned))  # the card's, other fields at their defaults
    assert by_level[1] == by_level[2] == dataclasses.asdict(base.penalties)
    own = Penalties(p1=0.3, p2=0.9)
    assert used(dataclasses.replace(base, learned_penalties=own))[0] == dataclasses.asdict(own)
    assert used(dataclasses.replace(base, similarity="mlp"))[0] == dataclasses.asdict(UNTUNED_LEARNED_PENALTIES)
    # the command line's --p1 overrides the tuned P1 at learned levels and keeps the rest of them
    import imagecodecs

    l8, r8 = s.as_uint(8)
    imagecodecs.imwrite(str(tmp_path / "l.png"), l8)
    imagecodecs.imwrite(str(tmp_path / "r.png"), r8)
    assert (
        main(
            [
                "match",
                str(tmp_path / "l.png"),
                str(tmp_path / "r.png"),
                "--out",
                str(tmp_path / "o"),
                "--model",
                "msaff",
                "--similarity",
                "cosine",
                "--levels",
                "2",
                "--learned-levels",
                "0",
                "--disp-min",
                "-8",
                "--disp-max",
                "8",
                "--p1",
                "0.9",
                "--quiet",
            ]
        )
        == 0
    )
    levels = {lv["index"]: lv for lv in json.loads((tmp_path / "o" / "metadata.json").read_text())["levels"]}
    assert levels[0]["penalties"] == dataclasses.asdict(Penalties(**{**tuned, "p1": 0.9}))
    assert levels[1]["penalties"]["p1"] == 0.9 and levels[1]["penalties"]["p2"] == base.penalties.p2
    # --p2 rescales the tuned penalties and keeps their edge shape (beta, alpha / P2, gamma / P2)
    assert (
        main(
            [
                "match",
                str(tmp_path / "l.png"),
                str(tmp_path / "r.png"),
                "--out",
                str(tmp_path / "o2"),
                "--model",
                "msaff",
                "--similarity",
                "cosine",
                "--levels",
                "2",
                "--learned-levels",
                "0",
                "--disp-min",
                "-8",
                "--disp-max",
                "8",
                "--p2",
                "3.8",
                "--quiet",
            ]
        )
        == 0
    )
    levels = {lv["index"]: lv for lv in json.loads((tmp_path / "o2" / "metadata.json").read_text())["levels"]}
    expected = dataclasses.asdict(Penalties(**{**tuned, "p2": 3.8, "alpha": 0.19, "gamma": 0.38}))
    assert levels[0]["penalties"] == pytest.approx(expected)
    assert levels[1]["penalties"] == pytest.approx(dataclasses.asdict(base.penalties.with_p2(3.8)))
    card["sgm"] = {"cosine": {"penalties": {"p1": 0.5}}}
    card_path.write_text(json.dumps(card))
    with pytest.raises(ModelError, match=r"msaff.card.json: sgm.cosine.penalties.p2: Field required"):
        used(base)
