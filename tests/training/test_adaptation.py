"""Adaptation without ground truth: pseudo-labels from agreeing, consistent matches, a fine-tune
from the shipped graph, an exported model whose card checks and that the command line uses."""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the training extra (torch) is not installed")

import tifffile  # noqa: E402

from service.inference import registry  # noqa: E402
from service.inference.card import sha256_file  # noqa: E402
from training.adaptation import FusionRecipe, adapt  # noqa: E402
from training.data.procedural import AerialSceneConfig, aerial_scene  # noqa: E402


@pytest.fixture(scope="module")
def manifest(tmp_path_factory):
    root = tmp_path_factory.mktemp("pairs")
    rng = np.random.default_rng(3)
    rows = []
    for i in range(2):
        s = aerial_scene(rng, AerialSceneConfig(size=(160, 224)))
        for side in ("left", "right"):
            tifffile.imwrite(root / f"p{i}_{side}.tif", (np.clip(getattr(s, side), 0, 1) * 255).astype(np.uint8))
        lo, hi = int(np.floor(np.nanmin(s.disparity))) - 2, int(np.ceil(np.nanmax(s.disparity))) + 2
        rows.append(f"p{i},p{i}_left.tif,p{i}_right.tif,{lo},{hi}")
    path = root / "pairs.csv"
    path.write_text("id,left,right,disp_min,disp_max\n" + "\n".join(rows) + "\n")
    return path


def test_adapting_writes_a_model_the_cli_uses_and_a_rerun_resumes(manifest, tmp_path, monkeypatch):
    out = tmp_path / "adapted"
    lines: list[str] = []
    quick = {"batch": 2}
    recipe = FusionRecipe(scenes=2, steps=40, pixels=1500, middlebury_pixels=0, check_scenes=1, pseudo_pixels=1500)
    kw = {"generated_share": 0.2, "int8": False, "overrides": quick, "fusion": recipe, "log": lines.append}
    adapt(manifest, "msaff", out, "mine", steps=2, refit_fusion=True, **kw)
    card = registry.get("mine", out)  # every file's SHA-256 checks
    doc = json.loads((out / "mine.card.json").read_text())
    ad = doc["training"]["adaptation"]
    shipped = registry.get("msaff")
    assert ad["base"] == {"name": "msaff", "sha256": shipped.sha256["msaff.onnx"]}
    assert [p["id"] for p in ad["pairs"]] == ["p0", "p1"]
    assert ad["pairs"][0]["sha256"]["left"] == sha256_file(manifest.parent / "p0_left.tif")
    for st in ad["pseudo_labels"]:
        assert 0 < st["kept"] <= st["agreeing"] <= st["consistent"] <= st["pixels"] == 160 * 224
    assert ad["steps"] == 2 and doc["training"]["initialised_from"]["sha256"] == shipped.sha256["msaff.onnx"]
    # msaff's fused similarity is the fusion model, whose classifier reads no feature: it was
    # refitted as a fusion model of its own, the pseudo-labels among its data, with the shipped
    # fusion's spec, penalties and occlusion threshold; the adapted card is a feature model
    assert card.similarities == ["cosine", "mlp"] and card.fusion is None and card.default_similarity == "cosine"
    assert "fusion" not in doc and ad["fusion"] == "refitted as mine-fusion"
    refit, base_fusion = registry.get("mine-fusion", out), registry.get("fusion")
    entry = refit.card["fusion"]
    assert refit.is_fusion and refit.fusion == out / "mine-fusion.onnx" and set(refit.sha256) == {"mine-fusion.onnx"}
    assert {"pseudo/p0", "pseudo/p1"} <= set(entry["trained_on"]) and entry["steps"] == 40
    assert entry["windows"] == base_fusion.card["fusion"]["windows"] and entry["cosine"] is False
    assert refit.sgm_penalties("fused") == base_fusion.sgm_penalties("fused")
    assert refit.occlusion_similarity("fused") == base_fusion.occlusion_similarity("fused")
    assert refit.card["training"]["adaptation"]["refitted_from"] == "fusion"
    # the command line matches with it
    from service.cli import main

    monkeypatch.setenv("DEEPSIM_MODELS_DIR", str(out))
    lo, hi = (int(v) for v in manifest.read_text().splitlines()[1].split(",")[3:5])
    res = tmp_path / "res"
    left, right = (str(manifest.parent / f"p0_{s}.tif") for s in ("left", "right"))
    args = [left, right, "--out", str(res), "--disp-min", str(lo), "--disp-max", str(hi), "--model", "mine"]
    assert main(["match", *args]) == 0
    assert json.loads((res / "metadata.json").read_text())["model"]["name"] == "mine"
    # a rerun with more steps keeps the labels and resumes the run
    monkeypatch.delenv("DEEPSIM_MODELS_DIR")
    lines.clear()
    adapt(manifest, "msaff", out, "mine", steps=3, **kw)
    assert sum("labels kept from an earlier run" in line for line in lines) == 2
    assert any("resumed" in line and "step 2" in line for line in lines)
    again = json.loads((out / "mine.card.json").read_text())
    assert again["training"]["adaptation"]["steps"] == 3
    # without the refit nothing of the fusion comes along: the fusion model is the shipped one
    assert "fusion" not in again and again["training"]["adaptation"]["fusion"] is None
    assert "fusion" not in again["training"]["inherited_from_base"]


def test_adapting_refuses_a_name_it_would_overwrite_and_an_unknown_base(manifest, tmp_path):
    with pytest.raises(ValueError, match="name of its own"):
        adapt(manifest, "msaff", tmp_path, "msaff", steps=1)
    with pytest.raises(registry.ModelError):
        adapt(manifest, "nope", tmp_path, "x", steps=1)
    with pytest.raises(ValueError, match="runs no feature network to adapt"):
        adapt(manifest, "fusion", tmp_path, "x", steps=1)
