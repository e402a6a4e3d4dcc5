"""The training subproject: architectures, data generators, mining, losses, loop, export."""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the training extra (torch) is not installed")

from scipy.ndimage import map_coordinates  # noqa: E402

from training import models  # noqa: E402
from training.data import folder as folder_data  # noqa: E402
from training.data.procedural import AerialSceneConfig, aerial_scene  # noqa: E402
from training.data.tiles import make_batch  # noqa: E402
from training.data.warping import SKIMAGE_PHOTOS, warped_scene  # noqa: E402
from training.evaluation import auc, inter_area  # noqa: E402
from training.losses import bce, triplet  # noqa: E402
from training.mining import Stage, mine  # noqa: E402

torch.set_num_threads(2)

FEATURE_MODELS = models.available("features")


def test_the_registry_holds_the_papers_architectures():
    assert set(FEATURE_MODELS) >= {"msaff", "unet32", "unet_attention"} and models.available("similarity") == ["mlp"]


@pytest.mark.parametrize("name", models.available())
def test_parameter_counts_are_the_papers(name):
    facts = models.facts(name)
    assert facts.parameters is not None, f"{name} declares no parameter count"
    assert models.count_parameters(models.create(name)) == facts.parameters


@pytest.mark.parametrize("name", FEATURE_MODELS)
def test_facts_describe_the_network(name):
    """Every parameter sits in one learning-rate group; the module's multiple is the declared one."""
    from training.loop import param_groups

    net = models.create(name)
    facts = models.facts(name)
    assert getattr(net, "multiple", 1) == facts.multiple and facts.receptive_field_px
    groups = param_groups(name, net, 1.0, [1.0, 0.5, 0.25])
    assert sum(len(g["params"]) for g in groups) == len(list(net.parameters()))


@pytest.mark.parametrize("name", FEATURE_MODELS)
def test_odd_sizes_give_full_resolution_features(name):
    net = models.create(name).eval()
    x = torch.randn(1, 1, 37, 53)
    xp, (h, w) = models.pad_to_multiple(x, net.multiple)
    assert xp.shape[-2] % net.multiple == 0 and xp.shape[-1] % net.multiple == 0
    with torch.no_grad():
        y = net(xp)[..., :h, :w]
    assert y.shape == (1, 64, 37, 53)


def test_unknown_model_refused():
    with pytest.raises(KeyError, match="unknown model"):
        models.create("resnet")


def _warp_back(s):
    h, w = s.shape
    yy = np.repeat(np.arange(h)[:, None], w, 1).astype(float)
    x = np.arange(w)[None, :] - np.nan_to_num(s.disparity)
    warped = map_coordinates(s.right.astype(np.float64), [yy, x], order=1)
    inside = (x >= 1) & (x <= w - 2)
    return warped, inside


@pytest.mark.parametrize("kind", ["aerial", "warped"])
def test_generator_disparity_passes_photometric_check(kind):
    rng = np.random.default_rng(3)
    if kind == "aerial":
        s = aerial_scene(rng, AerialSceneConfig(size=(128, 160), radiometry=False))
    else:
        s = warped_scene(rng, (128, 160))
    warped, inside = _warp_back(s)
    diff = np.abs(warped - s.left)
    ok = ~s.occluded & inside
    assert ok.mean() > 0.5
    print(f"{kind}: mean |warp - left| {diff[ok].mean():.4f} visible, {diff[s.occluded & inside].mean():.4f} occluded")
    assert np.median(diff[ok]) < 0.01
    assert diff[ok].mean() < 0.03
    if (s.occluded & inside).sum() > 50:
        assert diff[s.occluded & inside].mean() > 2 * diff[ok].mean()


def test_skimage_stereo_pair_is_never_a_texture():
    assert not any("motorcycle" in name or "stereo" in name for name in SKIMAGE_PHOTOS)


def _one_hot_features(match_x: np.ndarray, wr: int, f: int = 64):
    """Right feature at column c = one-hot(c mod f); left feature = that of its true match."""
    b, h, w = match_x.shape
    fr = torch.zeros(b, f, h, wr)
    cols = torch.arange(wr) % f
    fr[:, cols, :, torch.arange(wr)] = 1.0
    fl = torch.zeros(b, f, h, w)
    mx = torch.from_numpy(np.nan_to_num(match_x)).round().long() % f
    fl.scatter_(1, mx.unsqueeze(1), 1.0)
    return fl, fr


def test_mining_picks_true_matches_as_positives_never_as_negatives():
    rng = np.random.default_rng(0)
    b, h, w, margin = 2, 16, 24, 10
    d = rng.integers(-6, 7, (b, h, w)).astype(np.float32)
    match = np.arange(w, dtype=np.float32)[None, None, :] - d + margin
    occluded = rng.random((b, h, w)) < 0.2
    real = np.ones((b, h, w + 2 * margin), bool)
    fl, fr = _one_hot_features(match, w + 2 * margin)
    s = mine(fl, fr, torch.from_numpy(match), torch.from_numpy(occluded), torch.from_numpy(real), Stage(0, 1, 4))
    assert s.nocc.any()
    assert torch.allclose(s.pos[s.nocc], torch.ones(()), atol=1e-5)
    assert (s.neg[s.nocc] < 1e-5).all()  # offsets 1..4 never land on the true match
    assert not (s.nocc & torch.from_numpy(occluded)).any()
    assert s.occ.sum() > 0 and not (s.occ & ~torch.from_numpy(occluded)).any()
    # occluded pixels only ever produce negatives: the occlusion loss pushes their similarity down
    # one-hot features: S+ = 1 and S- = 0, so the gap term is max(0 - 1 + m, 0), zero under m = 1
    assert float(triplet(s, 0.3)) == pytest.approx(0.0, abs=1e-6)
    assert float(triplet(s, 1.5)) == pytest.approx(0.5, abs=1e-5)
    occ_term = float((s.occ_a + s.occ_b).clamp(min=0)[s.occ].mean())
    assert float(triplet(s, 1.5, occlusion=True)) == pytest.approx(0.5 + occ_term, abs=1e-5)


def _mined(match, wr, fl, fr, stage, **kw):
    b, h, w = match.shape
    none = torch.zeros(b, h, w, dtype=torch.bool)
    real = torch.ones(b, h, wr, dtype=torch.bool)
    return mine(fl, fr, torch.from_numpy(match), none, real, stage, generator=torch.Generator().manual_seed(0), **kw)


def test_hard_negatives_keep_the_most_similar_candidate():
    b, h, w, margin = 2, 16, 24, 32
    wr = w + 2 * margin
    match = np.broadcast_to(np.arange(w, dtype=np.float32) + margin, (b, h, w)).copy()
    # smooth features: cosine at offset o from the match is cos(o * pi / 16), falling over 0..16
    theta = torch.arange(wr, dtype=torch.float32) * np.pi / 16
    fr = torch.stack([theta.cos(), theta.sin()]).view(1, 2, 1, wr).expand(b, 2, h, wr).contiguous()
    tl = torch.from_numpy(match) * np.pi / 16
    fl = torch.stack([tl.cos(), tl.sin()], dim=1)
    one = _mined(match, wr, fl, fr, Stage(0, 1, 4))
    four = _mined(match, wr, fl, fr, Stage(0, 1, 4), negatives=4)
    assert one.nocc.all() and four.nocc.all()
    # hardest of 4 uniform offsets in [1, 4] lies near 1.6 px on average, one alone near 2.5 px
    assert float(four.neg.mean()) > float(one.neg.mean()) + 0.03
    assert (four.neg < np.cos(np.pi / 16) + 1e-5).all()  # never closer than b1 = 1 px
    assert torch.allclose(four.pos, torch.ones(()), atol=1e-5)


def test_far_negatives_reach_distant_look_alikes():
    b, h, w, margin = 2, 16, 24, 32
    wr = w + 2 * margin
    match = np.broadcast_to(np.arange(w, dtype=np.float32) + margin, (b, h, w)).copy()
    fl, fr = _one_hot_features(match, wr, f=12)  # a repeated texture: columns 12 px apart look alike
    near = _mined(match, wr, fl, fr, Stage(0, 1, 4), negatives=8)
    far = _mined(match, wr, fl, fr, Stage(0, 1, 4), negatives=8, far=24.0)
    assert near.nocc.all() and far.nocc.all()
    assert (near.neg < 1e-5).all()  # offsets 1..4 never meet the look-alike
    assert float((far.neg[far.nocc] > 0).float().mean()) > 0.2


def test_boundary_negatives_offer_the_surface_across_a_jump():
    b, h, w, margin = 1, 8, 40, 16
    wr = w + 2 * margin
    d = np.where(np.arange(w) < 20, 0.0, 6.0).astype(np.float32)  # a depth jump at column 20
    match = np.broadcast_to(np.arange(w, dtype=np.float32) - d + margin, (b, h, w)).copy()
    fr = torch.zeros(b, wr, h, wr)
    fr[:, torch.arange(wr), :, torch.arange(wr)] = 1.0  # one-hot: every right column is distinct
    # a fattening network: each left pixel looks like the right pixel of the *other* surface
    decoy = torch.from_numpy(np.arange(w, dtype=np.float32) - (6.0 - d) + margin).round().long()
    fl = torch.zeros(b, wr, h, w)
    fl[:, decoy, :, torch.arange(w)] = 1.0
    plain = _mined(match, wr, fl, fr, Stage(0, 1, 4))
    s = _mined(match, wr, fl, fr, Stage(0, 1, 4), boundary=8, boundary_weight=2.0)
    near = torch.from_numpy((np.abs(np.arange(w) - 19.5) < 8)[None, None, :].repeat(h, 1))
    assert (s.neg[near & s.nocc] > 0.999).all()  # the other surface is found and kept as the negative
    assert (s.neg[~near & s.nocc] < 1e-5).all() and (plain.neg[plain.nocc] < 0.999).all()
    assert torch.equal(s.weight[near], torch.full_like(s.weight[near], 3.0))
    assert torch.equal(s.weight[~near], torch.ones_like(s.weight[~near]))


def _tiny_config(name: str, steps: int) -> dict:
    return {
        "model": name,
        "seed": 0,
        "threads": 2,
        "bf16": True,
        "tile": [64, 64],
        "margin": 24,
        "batch": 2,
        "lr": 2e-3,
        "lr_factors": [1.0, 1.0, 1.0],
        "checkpoint_every": 1000,
        "steps_per_stage": [steps],
        "data": {"aerial": 0.5, "warped": 0.5, "pool": 2, "refresh": 0.0},
    }


def test_tiny_training_run_lowers_the_loss(tmp_path):
    from training.loop import train

    ckpt = train(_tiny_config("msaff", 20), tmp_path / "run", log=lambda *_: None)
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    first = np.mean([r["loss"] for r in rows[:4]])
    last = np.mean([r["loss"] for r in rows[-4:]])
    print(f"triplet loss, first 4 steps {first:.4f}, last 4 {last:.4f}")
    assert last < first
    assert ckpt.is_file()
    # resume: a second call continues from the checkpoint instead of starting again; a step named
    # in keep_checkpoints leaves its own checkpoint beside last.pt
    cfg = {**_tiny_config("msaff", 22), "keep_checkpoints": [21]}
    train(cfg, tmp_path / "run", log=lambda *_: None)
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows][-3:] == [20, 21, 22]
    assert torch.load(tmp_path / "run" / "step21.pt", weights_only=False)["step"] == 21
    # fine-tuning: "init" starts a new run from that checkpoint's weights (learning rate 0 here,
    # so they must come out unchanged), with its own step count
    ft = {
        **_tiny_config("msaff", 2),
        "init": str(ckpt),
        "lr": 0.0,
        "mlp_lr": 0.0,
        "negatives": 4,
        "far_negatives": 12.0,
    }
    out = train(ft, tmp_path / "ft", log=lambda *_: None)
    a, b = torch.load(ckpt, weights_only=False), torch.load(out, weights_only=False)
    assert b["step"] == 2
    weights = [name for name, _ in models.create("msaff").named_parameters()]  # not the batch-norm statistics
    for k in weights:
        assert torch.equal(a["model"][k], b["model"][k]), k


def test_bce_trains_the_mlp():
    rng = np.random.default_rng(1)
    sources = [(1.0, lambda r: warped_scene(r, (96, 128)))]
    batch = make_batch(sources, rng, 2, (64, 64), 24)
    net = models.create("msaff").eval()
    mlp = models.create("mlp")
    opt = torch.optim.Adam(mlp.parameters(), lr=1e-3)
    with torch.no_grad():
        fl, fr = net(torch.from_numpy(batch.left)), net(torch.from_numpy(batch.right))
    s = mine(
        fl,
        fr,
        torch.from_numpy(batch.match_x),
        torch.from_numpy(batch.occluded),
        torch.from_numpy(batch.right_real),
        Stage(0, 2, 8),
    )
    losses = []
    for _ in range(30):
        loss = bce(mlp, s, occlusion=True, generator=torch.Generator().manual_seed(0))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < losses[0]


@pytest.mark.parametrize("name", FEATURE_MODELS)
def test_training_and_export_parity(name, tmp_path, middlebury_root):
    from training.data import middlebury
    from training.data.tiles import INPUT_MEAN, INPUT_STD
    from training.export import export_checkpoint
    from training.loop import train

    ckpt = train(_tiny_config(name, 2), tmp_path / "run", log=lambda *_: None)
    cones = middlebury.load(str(middlebury_root), "cones").left[:101, :133]
    real = (cones - INPUT_MEAN) / INPUT_STD
    noise = np.random.default_rng(0).standard_normal((48, 80)).astype(np.float32)
    images = [noise, real.astype(np.float32)] if name == "msaff" else [noise]
    card = export_checkpoint(str(ckpt), str(tmp_path / "export"), images=images)
    assert card["parity_max_abs"]["features"] <= 1e-4
    assert card["parity_max_abs"]["mlp"] <= 1e-4
    for fname, info in card["files"].items():
        assert (tmp_path / "export" / fname).stat().st_size == info["bytes"]
    import onnx

    meta = {p.key: p.value for p in onnx.load(str(tmp_path / "export" / f"{name}.onnx")).metadata_props}
    assert meta["architecture"] == name and "input_mean" in meta and "commit" in meta


def test_folder_layout_reader(tmp_path):
    import imagecodecs

    pair = tmp_path / "pair1"
    pair.mkdir()
    rng = np.random.default_rng(0)
    img = (rng.random((20, 30)) * 255).astype(np.uint8)
    imagecodecs.imwrite(str(pair / "left.png"), img)
    imagecodecs.imwrite(str(pair / "right.png"), img)
    disp = np.full((20, 30), 2.5, np.float32)
    disp[0, 0] = np.inf
    with open(pair / "disparity.pfm", "wb") as f:
        f.write(b"Pf\n30 20\n-1.0\n")
        f.write(np.flipud(disp).astype("<f4").tobytes())
    (pair / "meta.json").write_text(json.dumps({"disparity_scale": 0.5, "sign": -1}))
    assert folder_data.pairs(tmp_path) == [pair]
    s = folder_data.load(pair)
    assert s.disparity[5, 5] == pytest.approx(-5.0) and np.isnan(s.disparity[0, 0])
    assert s.left.dtype == np.float32 and s.left.max() <= 1.0


def test_similarity_metrics():
    pos = np.array([0.9, 0.8, 0.7])
    neg = np.array([0.1, 0.2, 0.3])
    assert auc(pos, neg) == 1.0 and auc(neg, pos) == 0.0
    assert auc(np.array([0.5]), np.array([0.5])) == 0.5
    assert inter_area(pos, pos) == pytest.approx(1.0)
    assert inter_area(pos, neg) == 0.0


def test_int8_quantisation_of_an_export(tmp_path):
    """Static QDQ int8 of an exported graph: recorded in the card, found by the registry, close to fp32."""
    import onnxruntime as ort

    from service.inference import registry
    from training.export import export_checkpoint
    from training.loop import train
    from training.quantize import quantize

    ckpt = train(_tiny_config("msaff", 2), tmp_path / "run", log=lambda *_: None)
    export_checkpoint(str(ckpt), str(tmp_path / "export"))
    out = quantize(tmp_path / "export" / "msaff.onnx", None, count=4)
    card = json.loads((tmp_path / "export" / "msaff.card.json").read_text())
    assert card["int8"] == out.name and card["files"][out.name]["sha256"] == registry.sha256_file(out)
    found = registry.discover(tmp_path / "export")["msaff"]
    assert found.int8 == out and found.features.name == "msaff.onnx"
    registry.verify(found)
    x = np.random.default_rng(3).standard_normal((1, 1, 64, 96)).astype(np.float32)
    f32, i8 = (ort.InferenceSession(str(p), providers=["CPUExecutionProvider"]) for p in (found.features, out))
    a = f32.run(None, {f32.get_inputs()[0].name: x})[0]
    b = i8.run(None, {i8.get_inputs()[0].name: x})[0]
    assert float((a * b).sum(1).mean()) > 0.95  # unit feature vectors: mean cosine


def test_speed_benchmark_counts_every_multiply_add_of_the_shipped_graph():
    """benchmarks.learned_speed's count (on the ONNX graph) equals the PyTorch modules' count,
    the coarse scales and the head included (shape inference once lost everything after a Resize)."""
    from pathlib import Path

    from benchmarks.learned_speed import macs_per_pixel

    net = models.create("msaff").eval()
    total = 0

    def count(mod, inp, out):
        nonlocal total
        total += out.numel() * (mod.in_channels // mod.groups) * mod.kernel_size[0] * mod.kernel_size[1]

    for mod in net.modules():
        if isinstance(mod, torch.nn.Conv2d):
            mod.register_forward_hook(count)
    with torch.no_grad():
        net(torch.zeros(1, 1, 128, 128))
    graph = Path(__file__).resolve().parents[2] / "models" / "msaff.onnx"
    assert macs_per_pixel(graph, size=128) == pytest.approx(total / 128**2, rel=1e-9)
    assert total / 128**2 > 4e5


def test_card_curriculum_counts_only_the_steps_a_checkpoint_ran():
    from training.export import curriculum_text

    stages = [0, 0, 0, 0, 0, 0, 0, 1200, 400]
    assert curriculum_text(stages) == "1200 x (alpha 0, b 1-4); 400 x (alpha 0, b 1-4, occlusion)"
    assert curriculum_text(stages, 1200) == "1200 x (alpha 0, b 1-4)"
    assert curriculum_text(stages, 1300) == "1200 x (alpha 0, b 1-4); 100 x (alpha 0, b 1-4, occlusion)"


@pytest.mark.parametrize("native", [False, True])
def test_bf16_runs_only_where_the_device_has_it(tmp_path, monkeypatch, native):
    """A config asking for bf16 autocast gets it where the device computes bf16 natively, and
    float32 with a logged reason where bf16 would only be emulated (many times slower)."""
    import training.loop as loop

    monkeypatch.setattr(loop, "native_bf16", lambda device: native)
    said: list[str] = []
    loop.train({**_tiny_config("msaff", 1), "bf16": True}, tmp_path / "run", log=said.append)
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["precision"] == ("bf16" if native else "fp32")
    assert any("no native bf16" in s for s in said) is not native
    # the exported card's hardware line says what ran, read from the run's rows
    from training.export import platform_description, recorded_hardware

    ran = recorded_hardware(tmp_path / "run")
    assert ran == [("cpu", "bf16" if native else "fp32")]
    line = platform_description(ran)
    assert ("bf16 autocast" in line) is native and ("float32" in line) is not native
