"""Learned cost fusion: its inputs against a per-cell reference, and the fused cost in the
matcher (a known shift is recovered, the card lists it, the classifier's checksum is checked)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from service.pipeline.matching_cost.fusion.inputs import (
    CONTEXT_CHANNELS,
    CROSS_SCALE,
    RANGE_SCALE,
    RANGE_WINDOW,
    context_features,
    fusion_inputs,
    input_count,
)
from service.pipeline.volume import INVALID


def _reference(
    costs, context, offset, right_edge, prune_costs=(), prune=np.inf, right_winner=None, window=RANGE_WINDOW
):
    """The documented inputs, cell by cell in Python loops."""
    n, w, k = costs[0].shape
    valid = np.ones((n, w, k), bool)
    for c in costs:
        valid &= c < 1e29
    rows = []
    winners = np.zeros((n, w), np.float32)
    bests = []
    for c in costs:
        best = np.zeros((n, w))
        kb = np.zeros((n, w), int)
        margin = np.ones((n, w))
        for y in range(n):
            for x in range(w):
                cand = [kk for kk in range(k) if valid[y, x, kk]]
                if not cand:
                    continue
                kbest = min(cand, key=lambda kk: (c[y, x, kk], kk))
                kb[y, x], best[y, x] = kbest, c[y, x, kbest]
                far = [c[y, x, kk] for kk in cand if abs(kk - kbest) >= 2]
                margin[y, x] = min(far) - best[y, x] if far else 1.0
        bests.append((best, kb, margin))
    kb_last = bests[-1][1]
    has = valid.any(axis=2)
    winners = (offset + kb_last).astype(np.float32)
    # the lowest and highest winner among the pixels with candidates in the window around each
    r = window // 2
    wmin = np.full((n, w), np.inf, np.float32)
    wmax = np.full((n, w), -np.inf, np.float32)
    for y in range(n):
        for x in range(w):
            near = [
                winners[yy, xx]
                for yy in range(max(0, y - r), min(n, y + r + 1))
                for xx in range(max(0, x - r), min(w, x + r + 1))
                if has[yy, xx]
            ]
            if near:
                wmin[y, x], wmax[y, x] = min(near), max(near)
    kept = valid.copy()
    for y in range(n):
        for x in range(w):
            for kk in range(k):
                if not valid[y, x, kk]:
                    continue
                if prune_costs and all(costs[j][y, x, kk] - bests[j][0][y, x] > prune for j in prune_costs):
                    kept[y, x, kk] = False
                    continue
                row = []
                for c, (best, _, margin) in zip(costs, bests):
                    row += [c[y, x, kk], c[y, x, kk] - best[y, x], margin[y, x]]
                row += list(context[y, x])
                d = offset[y, x] + kk
                row += [np.clip((d - wmin[y, x]) / RANGE_SCALE, -2, 2), np.clip((wmax[y, x] - d) / RANGE_SCALE, -2, 2)]
                row.append(right_edge[y, min(max(x - d, 0), w - 1)])
                if right_winner is not None:
                    seen = right_winner[y, x - d] if 0 <= x - d < w else np.nan
                    row.append(np.clip((d - seen) / CROSS_SCALE, -2, 2) if np.isfinite(seen) else 2.0)
                rows.append(row)
    return np.array(rows, np.float32), valid, kept


@pytest.mark.parametrize(
    "prune, cross, window, noise",
    [
        (None, False, RANGE_WINDOW, False),
        (0.3, False, RANGE_WINDOW, False),
        (0.3, True, RANGE_WINDOW, False),
        (0.3, False, 5, False),
        (0.3, True, RANGE_WINDOW, True),
    ],
)
def test_fusion_inputs_match_a_per_cell_reference(prune, cross, window, noise):
    rng = np.random.default_rng(0)
    n, w, k = 12, 30, 7
    costs = [rng.random((n, w, k)).astype(np.float32) for _ in range(3)]
    for c in costs:
        c[rng.random((n, w, k)) < 0.15] = INVALID
    costs[0][3, 4] = INVALID  # a pixel with no candidate at all
    img = rng.random((n, w)).astype(np.float32)
    ctx = context_features(img, 0.05 if noise else None)
    offset = rng.integers(-5, 5, (n, w)).astype(np.int32)
    offset[:, 10:] += 20  # most winners far above those around the pixel without candidates
    args = ((1, 2), prune) if prune is not None else ()
    seen = None
    if cross:  # the right view's winners: some far off, some missing
        seen = (np.arange(w)[None, :] % 9 - 4 + rng.integers(-3, 25, (n, w))).astype(np.float32)
        seen[rng.random((n, w)) < 0.1] = np.nan
    x, valid, kept = fusion_inputs(costs, ctx, offset, ctx[:, :, 2], *args, right_winner=seen, range_window=window)
    ref, ref_valid, ref_kept = _reference(costs, ctx, offset, ctx[:, :, 2], *args, right_winner=seen, window=window)
    assert x.shape == (input_count(3, cross, noise), int(kept.sum())) == ref.T.shape
    if cross:  # every case of the input occurs: outside the image, no winner, clipped, in between
        last = ref[:, -1]
        assert (last == 2.0).any() and (last == -2.0).any() and ((np.abs(last) < 2) & (last != 0)).any()
    assert (valid == ref_valid).all() and (kept == ref_kept).all()
    if prune is None:
        assert (kept == valid).all()
    else:
        assert 0 < kept.sum() < valid.sum()
    np.testing.assert_allclose(x.T, ref, atol=1e-6)


def test_context_features_are_bounded_and_find_edges():
    img = np.zeros((32, 40), np.float32)
    img[:, 20:] = 1.0  # one vertical step at column 20
    ctx = context_features(img)
    assert ctx.shape == (32, 40, CONTEXT_CHANNELS)
    dist = ctx[:, :, 2]
    assert dist.min() == 0.0 and dist.max() <= 1.0
    assert (dist[:, 19:21] == 0).all()  # on the edge
    assert dist[5, 2] == pytest.approx(1.0)  # 16 px or more away: clipped
    assert dist[5, 10] == pytest.approx(9 / 16)


def test_image_noise_reads_added_noise_and_not_texture():
    """On a flat image the estimate follows the added noise (a quarter low: it keeps the flattest
    blocks); strong texture beside a flat half does not raise it; nodata pixels play no part."""
    from service.pipeline.noise import image_noise, pair_noise

    rng = np.random.default_rng(3)
    flat = np.full((160, 240), 0.5, np.float32)
    assert image_noise(flat) == 0.0
    reads = [image_noise(flat + rng.normal(0, s, flat.shape).astype(np.float32)) for s in (1 / 255, 3 / 255, 5 / 255)]
    for s, r in zip((1 / 255, 3 / 255, 5 / 255), reads, strict=True):
        assert 0.6 * s < r < 1.0 * s
    noisy = flat + rng.normal(0, 3 / 255, flat.shape).astype(np.float32)
    textured = noisy.copy()
    textured[:, 120:] += _texture(160, 120, 4) - 0.5  # grey std about 0.2 on the right half
    assert image_noise(textured) == pytest.approx(image_noise(noisy[:, :120]), rel=0.15)
    holes = textured.copy()
    valid = np.ones(holes.shape, bool)
    valid[:, 120:] = False
    holes[:, 120:] = 0.0  # nodata: a flat zero would read as no noise at all if it counted
    assert image_noise(holes, valid) == pytest.approx(image_noise(noisy[:, :120]), rel=0.15)
    assert pair_noise(noisy, textured) == pytest.approx(0.5 * (image_noise(noisy) + image_noise(textured)))


def test_the_noise_channel_is_the_share_of_grey_deviation_noise_explains():
    rng = np.random.default_rng(5)
    img = np.full((64, 96), 0.5, np.float32)
    img[:, 48:] = _texture(64, 48, 6)
    img += rng.normal(0, 3 / 255, img.shape).astype(np.float32)
    ctx = context_features(img, 3 / 255)
    assert ctx.shape == (64, 96, CONTEXT_CHANNELS + 1)
    np.testing.assert_array_equal(ctx[..., :CONTEXT_CHANNELS], context_features(img))
    share = ctx[..., CONTEXT_CHANNELS]
    assert share.min() >= 0.0 and share.max() <= 1.0
    assert np.median(share[:, 4:40]) > 0.8  # a flat noisy wall: its deviation is the noise
    assert np.median(share[:, 56:92]) < 0.1  # strong texture


def test_a_spec_with_the_noise_input_counts_it_and_round_trips_through_a_card(card):
    from service.pipeline.matching_cost.fusion.spec import FusionSpec

    plain = FusionSpec(census=(5,), aggregated=(0, 1), cosine=False)
    noisy = FusionSpec(census=(5,), aggregated=(0, 1), cosine=False, noise_input=True)
    assert noisy.inputs == plain.inputs + 1 == input_count(plain.costs, False, True)
    assert "noise_input" not in plain.as_card() and noisy.as_card()["noise_input"] is True
    entry = {**card.card["fusion"], **noisy.as_card()}
    copy = dataclasses.replace(card, card={**card.card, "fusion": entry})
    assert FusionSpec.from_card(copy).noise_input is True


def test_the_noise_ratio_follows_noise_against_texture_and_sets_the_factor():
    """``noise_ratio`` is the noise over the weaker texture: low on a clean textured pair, rising
    with added noise, higher on faint texture; ``noise_scale`` is 1, then a ramp, then its max."""
    from service.pipeline.matching_cost.fusion.spec import FusionSpec
    from service.pipeline.noise import noise_ratio, noise_scale, ramp

    rng = np.random.default_rng(8)
    left = _texture(96, 128, 1)
    right = np.roll(left, -3, axis=1)
    ratios = []
    for s in (0.0, 2 / 255, 5 / 255):
        a = left + rng.normal(0, s, left.shape).astype(np.float32)
        b = right + rng.normal(0, s, right.shape).astype(np.float32)
        ratios.append(noise_ratio(a, b))
    assert ratios[0] < 0.1 and ratios[0] < ratios[1] < ratios[2]
    faint = 0.5 + 0.1 * (left - 0.5)
    noise = rng.normal(0, 2 / 255, left.shape).astype(np.float32)
    assert noise_ratio(faint + noise, np.roll(faint, -3, axis=1) + noise) > ratios[1]
    entry = ramp(0.5, 0.7, 3)
    assert entry == {"from": 0.5, "to": 0.7, "max": 3.0}
    with pytest.raises(ValueError, match="noise ramp"):
        ramp(0.7, 0.5, 3)
    assert noise_scale(10.0, None) == 1.0
    assert [noise_scale(r, entry) for r in (0.0, 0.5, 0.6, 0.7, 5.0)] == pytest.approx([1, 1, 2, 3, 3])
    for bad in ({"from": 0.7, "to": 0.5, "max": 3.0}, {"from": 0.5, "to": 0.7, "max": 0.5}, {"from": 0.5}):
        with pytest.raises(ValueError, match="noise_adaptive"):
            FusionSpec(census=(5,), aggregated=(0, 1), cosine=False, noise_adaptive=bad)


def test_a_noisy_pair_smooths_the_aggregated_inputs_more_and_its_mirror_too(card):
    """With ``noise_adaptive`` a clean pair keeps the card's aggregation penalties exactly (the
    same volume as without the entry); a noisy faint pair gets them times the max, and so does
    its mirrored view; the entry round-trips through the card."""
    from service.pipeline.matching_cost.fusion.cost import FusedCost
    from service.pipeline.matching_cost.fusion.spec import FusionSpec
    from service.pipeline.noise import noise_ratio
    from service.pipeline.sgm import Penalties

    base = FusionSpec.from_card(card)
    spec = dataclasses.replace(base, noise_adaptive={"from": 0.5, "to": 0.7, "max": 3.0})
    entry = {**card.card["fusion"], **spec.as_card()}
    assert FusionSpec.from_card(dataclasses.replace(card, card={**card.card, "fusion": entry})) == spec
    plain = dataclasses.replace(base, noise_adaptive=None)
    assert "noise_adaptive" not in plain.as_card()
    rng = np.random.default_rng(9)
    left = _texture(48, 80, 2)
    ok = np.ones(left.shape, bool)
    lo, hi = np.full(left.shape, 0, np.int32), np.full(left.shape, 8, np.int32)
    clean = FusedCost(card, spec=spec)
    clean.prepare(left, np.roll(left, -4, axis=1), ok, ok)
    assert clean.aggregation_scale == 1.0
    assert [p for _, p in clean._aggregated()] == [Penalties(**spec.penalties)] * len(spec.aggregated)
    without = FusedCost(card, spec=plain)
    without.prepare(left, np.roll(left, -4, axis=1), ok, ok)
    np.testing.assert_array_equal(clean.volume(slice(0, 48), lo, hi).cost, without.volume(slice(0, 48), lo, hi).cost)
    faint = (0.5 + 0.05 * (left - 0.5) + rng.normal(0, 3 / 255, left.shape)).astype(np.float32)
    faint_r = (np.roll(0.5 + 0.05 * (left - 0.5), -4, axis=1) + rng.normal(0, 3 / 255, left.shape)).astype(np.float32)
    assert noise_ratio(faint, faint_r) > 0.7
    noisy = FusedCost(card, spec=spec)
    noisy.prepare(faint, faint_r, ok, ok)
    assert noisy.aggregation_scale == 3.0
    # the spec's penalties times 3, written out: P1, P2, and alpha and gamma with P2 (beta kept)
    base = spec.penalties
    expected = {k: 3 * base[k] for k in ("p1", "p2", "alpha", "gamma")} | {"beta": base["beta"], "adaptive": True}
    for _, p in noisy._aggregated():
        assert {k: getattr(p, k) for k in expected} == pytest.approx(expected)
    assert len(noisy._aggregated()) == len(spec.aggregated)
    mirror = noisy.mirror()
    mirror.prepare(faint_r[:, ::-1], faint[:, ::-1], ok, ok)
    assert mirror.aggregation_scale == 3.0


def _share_at(disparity: np.ndarray, d: float) -> float:
    """The share of the pixels away from the borders whose disparity is within 1 px of ``d``."""
    inner = disparity[4:-4, 8:-8]
    return float((np.abs(inner - d) <= 1).mean())


def _texture(h, w, seed=0):
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(seed)
    return np.clip(0.5 + 0.2 * gaussian_filter(rng.standard_normal((h, w)), 1.2) / 0.25, 0, 1).astype(np.float32)


@pytest.fixture(scope="module")
def card():
    """The shipped fusion model's card (its classifier, penalties and spec)."""
    from service.inference import registry

    return registry.get("fusion")


@pytest.fixture(scope="module")
def msaff():
    """The shipped feature model's card (its cosine, for the specs that read one)."""
    from service.inference import registry

    return registry.get("msaff")


def test_card_offers_the_fused_similarity(card):
    from service.pipeline.matching_cost.fusion.spec import FusionSpec

    assert card.similarities == ["fused"] and card.fusion is not None and card.features is None
    spec = FusionSpec.from_card(card)
    assert card.card["fusion"]["inputs"] == spec.inputs == input_count(spec.costs, spec.cross_check, spec.noise_input)


def test_right_winners_are_the_right_views_cosine_winner_take_all(msaff):
    """Per right pixel, the disparity whose left pixel x' + d has the highest cosine, over the
    whole range, against a loop over the range; missing where no valid left pixel is in reach."""
    from service.pipeline.matching_cost.learned import LearnedCost

    h, w = 20, 150
    left = _texture(h, w, 1)
    right = np.roll(left, -3, axis=1)
    ok_l, ok_r = np.ones((h, w), bool), np.ones((h, w), bool)
    ok_l[:, 60:64] = False  # nodata on the left: never a winner
    cost = LearnedCost(msaff, "cosine", threads=1)
    cost.prepare(left, right, ok_l, ok_r)
    rows = slice(2, 19)
    got = cost.right_winners(rows, -2, 70)
    fl, fr = cost._strip_features(rows)
    want = np.full(got.shape, np.nan, np.float32)
    for y in range(got.shape[0]):
        for x in range(w):
            best, arg = -np.inf, np.nan
            for d in range(-2, 71):
                if 0 <= x + d < w and ok_l[rows][y, x + d]:
                    sim = float(fl[y, x + d] @ fr[y, x])
                    if sim > best:
                        best, arg = sim, d
            want[y, x] = arg
    assert np.isnan(got[:, -1]).sum() == 0 and np.isnan(want).sum() == np.isnan(got).sum()
    agree = (got == want) | (np.isnan(got) & np.isnan(want))
    assert agree.mean() > 0.999  # ties between float32 products may fall either way
    assert (np.abs(got[:, 10:140] - 3) <= 1).mean() > 0.9  # the shift, mostly


def test_fused_cost_recovers_a_known_shift(card):
    """A textured pair shifted by 5 px: the fused cost's winner-take-all finds it at every
    pixel whose right match is inside the image, and its cost is the clipped, scaled NLL."""
    from service.pipeline.matching_cost.fusion.cost import NLL_CLIP, NLL_SCALE, FusedCost

    left = _texture(64, 96)
    right = np.roll(left, -5, axis=1)
    cost = FusedCost(card)
    ok = np.ones(left.shape, bool)
    cost.prepare(left, right, ok, ok)
    lo = np.full(left.shape, -8, np.int32)
    hi = np.full(left.shape, 12, np.int32)
    vol = cost.volume(slice(0, 64), lo, hi)
    valid = vol.cost < 1e29
    assert (vol.cost[valid] >= 0).all() and (vol.cost[valid] <= NLL_SCALE * NLL_CLIP + 1e-6).all()
    d = vol.offset + np.argmin(vol.cost, axis=2)
    inner = (slice(4, 60), slice(16, 86))
    assert (d[inner] == 5).mean() > 0.99
    sim = cost.similarity(np.take_along_axis(vol.cost, (d - vol.offset)[:, :, None], axis=2)[:, :, 0])
    assert sim[inner].mean() > 0.5


def test_cross_check_input_reads_the_right_views_winners(msaff):
    """With ``cross_check`` the inputs have one more row: 0 at the true shift's cells, where
    the right view agrees, and the signed gap to the right winner elsewhere."""
    from service.pipeline.matching_cost.fusion.cost import FusedCost
    from service.pipeline.matching_cost.fusion.spec import FusionSpec

    left = _texture(48, 96, seed=2)
    right = np.roll(left, -5, axis=1)
    ok = np.ones(left.shape, bool)
    lo, hi = np.full(left.shape, -4, np.int32), np.full(left.shape, 12, np.int32)
    spec = FusionSpec(aggregated=(0,), cross_check=True)
    cost = FusedCost(msaff, spec=spec, classifier=False)
    cost.prepare(left, right, ok, ok)
    blocks = list(cost.inputs(slice(0, 48), lo, hi))
    x = np.concatenate([b[2] for b in blocks], axis=1)
    assert x.shape[0] == spec.inputs == input_count(spec.costs) + 1
    # the kept cells in the inputs' (C) order: (row, column, band index)
    cells = np.concatenate([np.argwhere(b[4]) + [b[0], 0, 0] for b in blocks])
    d = lo[cells[:, 0], cells[:, 1]] + cells[:, 2]
    inner = (cells[:, 1] >= 20) & (cells[:, 1] < 90) & (cells[:, 0] >= 4) & (cells[:, 0] < 44)
    gap = x[-1]
    assert (gap[inner & (d == 5)] == 0).mean() > 0.95
    assert (gap[inner & (d == 9)] == (9 - 5) / CROSS_SCALE).mean() > 0.95


def test_fused_blocks_do_not_change_the_result(card, monkeypatch):
    """The classifier runs on blocks of rows whose inputs reach RANGE_WINDOW // 2 rows beyond the
    block: blocks of two rows give exactly the volume of one block."""
    from service.pipeline.matching_cost.fusion import cost as fused

    left = _texture(40, 96, seed=3)
    right = np.roll(left, -3, axis=1)
    ok = np.ones(left.shape, bool)
    lo = np.full(left.shape, -6, np.int32)
    hi = np.full(left.shape, 10, np.int32)

    def volume():
        cost = fused.FusedCost(card)
        cost.prepare(left, right, ok, ok)
        return cost.volume(slice(0, 40), lo, hi).cost

    whole = volume()
    monkeypatch.setattr(fused, "CELLS_PER_RUN", 2 * 96 * 17)
    np.testing.assert_allclose(volume(), whole, rtol=1e-6, atol=1e-6)


def _pair(tmp_path, shift=4):
    import imagecodecs

    left = (_texture(64, 96) * 255).astype(np.uint8)
    right = np.roll(left, -shift, axis=1)
    imagecodecs.imwrite(str(tmp_path / "l.png"), left)
    imagecodecs.imwrite(str(tmp_path / "r.png"), right)
    return str(tmp_path / "l.png"), str(tmp_path / "r.png")


def _models_with(tmp_path, model="msaff", **card_fields):
    """A copy of models/ whose card of ``model`` has ``card_fields`` set."""
    import json
    import shutil

    from service.inference import registry

    dest = tmp_path / "models"
    shutil.copytree(registry.models_dir(), dest)
    path = dest / f"{model}.card.json"
    doc = json.loads(path.read_text())
    doc.update(card_fields)
    path.write_text(json.dumps(doc))
    return dest


@pytest.mark.parametrize("default", [True, False])
def test_the_card_default_decides_the_cli_model_and_similarity(tmp_path, monkeypatch, default):
    """Without --model the model whose card says default runs, with its card's similarity and
    learned levels; with no default card, ncc. The disparity of a known 4 px shift comes back."""
    import json

    import tifffile

    from service.cli import main

    monkeypatch.setenv(
        "DEEPSIM_MODELS_DIR",
        str(_models_with(tmp_path, "fusion", default=default, default_similarity="fused", default_learned_levels=[0])),
    )
    left, right = _pair(tmp_path)
    out = tmp_path / "o"
    assert main(["match", left, right, "--out", str(out), "--disp-min", "-8", "--disp-max", "8", "--quiet"]) == 0
    meta = json.loads((out / "metadata.json").read_text())
    if default:
        assert meta["model"]["name"] == "fusion" and meta["model"]["similarity"] == "fused"
        assert meta["parameters"]["learned_levels"] == [0]
        assert [lv["matcher"] for lv in meta["levels"]][-1] == "fusion"
    else:
        assert meta["model"]["name"] == "ncc"
    disp = tifffile.imread(out / "disparity.tif")
    assert (np.abs(disp[4:60, 16:86] - 4) < 0.5).mean() > 0.99


def test_a_similarity_the_model_does_not_ship_is_refused(tmp_path, monkeypatch, capsys):
    import json

    from service.cli import main

    models = _models_with(tmp_path)
    doc = json.loads((models / "msaff.card.json").read_text())
    del doc["moved"]  # no fusion of its own and none it moved to
    doc.pop("default_similarity", None)  # a card may not name as its default what it lacks
    (models / "msaff.card.json").write_text(json.dumps(doc))
    monkeypatch.setenv("DEEPSIM_MODELS_DIR", str(models))
    left, right = _pair(tmp_path)
    rc = main(
        ["match", left, right, "--out", str(tmp_path / "o"), "--model", "msaff", "--similarity", "fused", "--quiet"]
    )
    assert rc == 2 and "does not ship the fused similarity" in capsys.readouterr().err


def test_training_a_fusion_classifier_writes_a_graph_its_card_checks(tmp_path, monkeypatch):
    """``python -m training fuse`` on two small generated scenes, a classifier that reads msaff's
    cosine: the graph is written beside msaff's card with its SHA-256 (its fused similarity is
    its own again, no longer the fusion model's), verifies, and runs in the matcher (exported
    parity recorded)."""
    import json

    from service.inference import registry
    from service.pipeline.config import MatchConfig
    from service.pipeline.matcher import match
    from training.__main__ import main as training_main

    models = _models_with(tmp_path)
    old = registry.sha256_file(models / "fusion.onnx")
    monkeypatch.setenv("DEEPSIM_MODELS_DIR", str(models))
    assert (
        training_main(
            ["fuse", "--middlebury", "", "--scenes", "2", "--steps", "150", "--pixels", "500", "--check-scenes", "2"]
        )
        == 0
    )
    card = registry.get("msaff", models)
    entry = json.loads((models / "msaff.card.json").read_text())["fusion"]
    assert card.fusion == models / "msaff-fusion.onnx" and card.sha256["msaff-fusion.onnx"] == registry.sha256_file(
        card.fusion
    )
    assert card.moved == {} and "fused" in card.similarities and card.fusion_reads_features
    assert registry.sha256_file(models / "fusion.onnx") == old  # the fusion model is left as it was
    assert entry["parity_max_abs"] < 1e-4 and entry["cells"] > 0 and entry["inputs"] == input_count(3)
    # a fixed step budget: the same classifier on every machine, and one that learned something
    # (winner-take-all on the check scenes better than its raw NCC input; untrained: worse)
    wta = entry["wta_D1_check_scenes"]
    assert wta["fused"] < wta["ncc3"], wta
    left = _texture(48, 80)
    r = match(
        left,
        np.roll(left, -2, axis=1),
        -4,
        6,
        config=MatchConfig(model="msaff", similarity="fused", learned_levels=(0,)),
    )
    # and it runs in the matcher, which finds the shift
    assert _share_at(r.disparity, 2) > 0.9, _share_at(r.disparity, 2)


def test_the_fused_levels_use_the_sgm_paths_of_the_card(card, monkeypatch):
    """The card's fusion.sgm_directions sets the paths of the SGM over the fused cost; NCC levels
    keep MatchConfig.directions."""
    from service.pipeline import level
    from service.pipeline.config import MatchConfig
    from service.pipeline.matcher import match

    used = []
    real = level.aggregate_blocks

    def spy(blocks, penalties, guide, directions, *args):
        used.append(len(directions))
        return real(blocks, penalties, guide, directions, *args)

    monkeypatch.setattr(level, "aggregate_blocks", spy)
    left = _texture(48, 80)
    match(
        left,
        np.roll(left, -2, axis=1),
        -4,
        6,
        config=MatchConfig(model="fusion", similarity="fused", levels=2, learned_levels=(0,)),
    )
    assert card.card["fusion"]["sgm_directions"] == 4
    # level 1 (NCC): 8 paths, both views; level 0 (fused): the card's 4, both views
    assert used == [8, 8, 4, 4]


def test_range_window_is_odd_and_read_from_the_card():
    from service.inference import registry
    from service.pipeline.matching_cost.fusion.spec import FusionSpec

    with pytest.raises(ValueError, match="odd"):
        FusionSpec(range_window=8)
    spec = FusionSpec(aggregated=(0,), range_window=25)
    assert spec.as_card()["range_window"] == 25 and spec.inputs == FusionSpec(aggregated=(0,)).inputs
    shipped = registry.get("fusion")
    # a card written before the window was recorded reads as the 9 px it was trained with
    assert FusionSpec.from_card(shipped).range_window == shipped.card["fusion"].get("range_window", RANGE_WINDOW) == 9


def test_a_spec_without_the_cosine_fuses_ncc_alone(msaff):
    """``cosine=False``: the inputs are those of the NCC costs (the same values as with the
    cosine, its rows gone), the winner ranges come from the aggregated NCC, and the feature
    network is never built; options that read the cosine are refused."""
    from service.pipeline.matching_cost.fusion.cost import FusedCost
    from service.pipeline.matching_cost.fusion.spec import FusionSpec

    left = _texture(40, 80, seed=3)
    right = np.roll(left, -4, axis=1)
    ok = np.ones(left.shape, bool)
    lo, hi = np.full(left.shape, -3, np.int32), np.full(left.shape, 10, np.int32)
    xs = {}
    for cosine in (True, False):
        spec = FusionSpec(aggregated=(0,), cosine=cosine)
        cost = FusedCost(msaff, spec=spec, classifier=False)
        assert (cost.learned is None) == (not cosine)
        cost.prepare(left, right, ok, ok)
        blocks = list(cost.inputs(slice(0, 40), lo, hi))
        xs[cosine] = np.concatenate([b[2] for b in blocks], axis=1)
        assert xs[cosine].shape[0] == spec.inputs == input_count(2 + cosine)
    assert cost.feature_seconds == 0.0
    with_cos, without = xs[True], xs[False]
    assert np.array_equal(without[:9], np.concatenate([with_cos[:6], with_cos[9:12]]))
    # away from the borders the aggregated NCC's winners are all the true shift: a cell at it
    # lies at both ends of its winner range, one 3 px off lies 3 px beyond
    cells = np.concatenate([np.argwhere(b[4]) + [b[0], 0, 0] for b in blocks])
    d = lo[cells[:, 0], cells[:, 1]] + cells[:, 2]
    inner = (cells[:, 1] >= 16) & (cells[:, 1] < 72) & (cells[:, 0] >= 6) & (cells[:, 0] < 34)
    assert (without[9:11, inner & (d == 4)] == 0).mean() > 0.95
    assert (without[9, inner & (d == 7)] == 3 / 8).mean() > 0.95
    with pytest.raises(ValueError, match="read the cosine"):
        FusionSpec(aggregated=(0,), cosine=False, cross_check=True)
    with pytest.raises(ValueError, match="needs an aggregated NCC"):
        FusionSpec(cosine=False)


def test_a_classifier_trained_without_the_cosine_runs_without_features(tmp_path, monkeypatch):
    """``training fuse --without-cosine`` writes the fusion model (its own card, no feature graph,
    the penalties and threshold it had kept), whose fused levels never run the feature network;
    ``--name`` writes a new fusion model beside it; msaff's card is left alone."""
    import json

    from service.inference import registry
    from service.pipeline.config import MatchConfig
    from service.pipeline.matcher import match
    from service.pipeline.matching_cost.learned import LearnedCost
    from training.__main__ import main as training_main

    models = _models_with(tmp_path)
    before = {name: json.loads((models / f"{name}.card.json").read_text()) for name in ("msaff", "fusion")}
    monkeypatch.setenv("DEEPSIM_MODELS_DIR", str(models))
    args = ["fuse", "--middlebury", "", "--scenes", "2", "--steps", "150", "--pixels", "500", "--check-scenes", "2"]
    assert training_main([*args, "--aggregated", "0", "--without-cosine"]) == 0
    doc = json.loads((models / "fusion.card.json").read_text())
    entry = doc["fusion"]
    assert entry["cosine"] is False and entry["inputs"] == input_count(2) and "--without-cosine" in entry["command"]
    wta = entry["wta_D1_check_scenes"]  # trained (a fixed step budget): better than its raw NCC input
    assert wta["fused"] < wta["ncc3"], wta
    assert (
        doc["sgm"] == before["fusion"]["sgm"] and doc["occlusion"] == before["fusion"]["occlusion"] and doc["default"]
    )
    assert doc["files"]["fusion.onnx"] != before["fusion"]["files"]["fusion.onnx"]  # a new classifier
    assert json.loads((models / "msaff.card.json").read_text()) == before["msaff"]

    def refuse(*_args, **_kw):
        raise AssertionError("the feature network ran")

    monkeypatch.setattr(LearnedCost, "prepare", refuse)
    left = _texture(48, 80)
    config = MatchConfig(model="fusion", similarity="fused", learned_levels=(0,))
    r = match(left, np.roll(left, -2, axis=1), -4, 6, config=config)
    assert _share_at(r.disparity, 2) > 0.9, _share_at(r.disparity, 2)
    fusion = registry.get("fusion", models)
    assert fusion.fusion == models / "fusion.onnx" and fusion.features is None
    # a fusion model of its own name: a new card, not the default, without penalties of its own
    assert training_main([*args, "--aggregated", "0", "--without-cosine", "--name", "mine"]) == 0
    mine = registry.get("mine", models)
    assert mine.is_fusion and mine.fusion == models / "mine.onnx" and set(mine.sha256) == {"mine.onnx"}
    assert not mine.card.get("default") and mine.sgm_penalties("fused") is None and mine.similarities == ["fused"]
    assert "--name mine" in mine.card["fusion"]["command"] and registry.default_model(models) == "fusion"
    with pytest.raises(SystemExit):  # a classifier that reads the cosine belongs in msaff's card
        training_main([*args, "--name", "mine"])


def test_weak_features_add_the_same_cells_with_their_cosine(tmp_path, monkeypatch):
    """``training fuse --weak-features DIR``: the same pixels again, with the cosine of DIR's
    feature graph (here the shipped one with its weights perturbed): without pruning (which reads
    the cosine) twice the cells; the card names the weak graph; the model's own graph is refused."""
    import json
    import shutil

    import onnx
    from onnx import numpy_helper

    from service.inference import card as card_schema
    from training.__main__ import main as training_main

    models = _models_with(tmp_path)
    weak = tmp_path / "weak"
    shutil.copytree(models, weak)
    graph = onnx.load(str(weak / "msaff.onnx"))
    rng = np.random.default_rng(0)
    for init in graph.graph.initializer:
        w = numpy_helper.to_array(init)
        if w.ndim == 4:  # convolution weights
            init.CopyFrom(numpy_helper.from_array((w * rng.uniform(0.5, 1.5, w.shape)).astype(w.dtype), init.name))
    onnx.save(graph, str(weak / "msaff.onnx"))
    doc = card_schema.load(weak / "msaff.card.json")
    doc.record_file(weak / "msaff.onnx")
    card_schema.save(doc, weak / "msaff.card.json")
    monkeypatch.setenv("DEEPSIM_MODELS_DIR", str(models))
    args = ["fuse", "--middlebury", "", "--scenes", "1", "--steps", "50", "--pixels", "300", "--check-scenes", "1"]
    args += ["--prune", "inf"]
    cells = {}
    for extra in ([], ["--weak-features", str(weak)]):
        assert training_main([*args, "--aggregated", "0", *extra]) == 0
        entry = json.loads((models / "msaff.card.json").read_text())["fusion"]
        cells[bool(extra)] = entry["cells"]
    assert cells[True] == 2 * cells[False]
    assert entry["weak_features"][0]["features_sha256"] == doc.files["msaff.onnx"].sha256
    assert "--weak-features" in entry["command"] and len(entry["trained_on"]) == 4
    with pytest.raises(ValueError, match="the same feature graph"):
        training_main([*args, "--weak-features", str(models)])


def test_a_strip_of_the_fused_cost_holds_what_its_memory_model_counts(card, monkeypatch):
    """NumPy's allocations while one view's fused cost makes a strip's row blocks (tracemalloc,
    which NumPy reports its buffers to; onnxruntime's own are not seen) peak within what
    ``view_work_bytes`` counts for a view (per cell its base volumes and FUSED_WORK_CELL_BYTES,
    per pixel each cost's statistics) and its NCC strips; and above 60% of it (the model is not
    loose). The classifier's per-run arrays are made small here, and the strip is 1024 px wide as
    a level's are: at a level's size the per-run arrays are a few MB beside hundreds, and the
    cosine's per-chunk temporaries (64 columns) a small share of the strip's cells."""
    import tracemalloc

    from service.pipeline import memory
    from service.pipeline.matching_cost.fusion import cost as fused
    from service.pipeline.matching_cost.ncc import ZeroMeanNCC

    monkeypatch.setattr(fused, "CELLS_PER_RUN", 4096)
    h, w = 32, 1024
    left = _texture(h, w, seed=4)
    right = np.roll(left, -6, axis=1)
    ok = np.ones(left.shape, bool)
    lo, hi = np.full(left.shape, -10, np.int32), np.full(left.shape, 30, np.int32)
    cost = fused.FusedCost(card, threads=1)
    cost.prepare(left, right, ok, ok)
    rows = slice(0, h)
    cost.blocks(rows, lo, hi)  # the strip's features, inferred once and cached
    tracemalloc.start()
    try:
        blocks = cost.blocks(rows, lo, hi)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    spec = cost.spec
    cells, pixels = h * w * (hi - lo + 1).max(), h * w
    per_cell, per_pixel = memory.fusion_view_bytes(spec)
    model = cells * per_cell + pixels * (per_pixel + len(spec.windows) * ZeroMeanNCC.bytes_per_pixel)
    assert sum(b.cost.size for b in blocks) == cells
    assert 0.6 * model < peak <= model, (peak, model, peak / cells)


def test_progress_moves_inside_the_fused_cost_and_the_upward_pass():
    """A fused level cut into strips reports its planning, the upward pass and the fused cost's
    steps (volumes, aggregations, statistics, classifier runs), in order and never backwards;
    before 2026-12-25 the progress of a 1024^2 default match sat still for most of its level."""
    from service.pipeline.config import MatchConfig
    from service.pipeline.matcher import match

    left = _texture(96, 160, seed=7)
    right = np.roll(left, -3, axis=1)
    seen: list[tuple[float, str]] = []
    config = MatchConfig(model="fusion", similarity="fused", learned_levels=(0,), levels=1, memory_budget_mb=0.5)
    r = match(left, right, -6, 10, config=config, progress=lambda f, stage: seen.append((f, stage)))
    assert r.levels[0].strips > 1
    fractions = [f for f, _ in seen]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    stages = [s for _, s in seen]
    assert any("upward pass, planning the strips" in s for s in stages)
    assert any("upward pass, rows" in s and "fused cost: classifier" in s for s in stages)
    assert any("fused cost: sgm-census5 aggregation" in s for s in stages)
    assert any("both views matched" in s for s in stages) and stages[-1] == "done"
    assert len(set(fractions)) > 10
