"""service.plan and service.run: the request resolved against the cards into a MatchConfig, and
applied as given."""

import dataclasses
import json
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest

from service.core.request import MatchParams, MatchRequest, RequestError
from service.pipeline.config import NCC_PENALTIES, MatchConfig
from service.pipeline.matching_cost import ZeroMeanNCC
from service.pipeline.penalties import level_penalties
from service.plan import config_for, resolve
from service.run import run_match


def resolve_model(params: MatchParams):
    r = resolve(params)
    return r.model, r.similarity, r.card


def _models_copy(folder: Path, edit: Callable[[dict], None]) -> Path:
    """``folder`` holding the shipped models (msaff and fusion), msaff's card changed by ``edit``."""
    from service.inference import registry

    for f in [*registry.models_dir().glob("msaff*"), *registry.models_dir().glob("fusion*")]:
        shutil.copy(f, folder / f.name)
    card_path = folder / "msaff.card.json"
    card = json.loads(card_path.read_text())
    edit(card)
    card_path.write_text(json.dumps(card))
    return folder


def test_config_for_leaves_its_base_alone():
    base = MatchConfig(levels=2, memory_budget_mb=64.0)
    cfg = config_for(MatchParams(model="ncc", levels=3, p1=0.2), base)
    assert base == MatchConfig(levels=2, memory_budget_mb=64.0)
    assert (cfg.levels, cfg.p1, cfg.memory_budget_mb, cfg.model) == (3, 0.2, 64.0, "ncc")


def test_learned_levels_default_to_the_card_and_yield_to_the_request():
    from service.inference import registry

    card = registry.get("msaff")
    assert config_for(MatchParams(model="msaff")).learned_levels == card.default_learned_levels
    assert config_for(MatchParams(model="msaff", learned_levels=(0,))).learned_levels == (0,)
    assert config_for(MatchParams(model="msaff"), MatchConfig(learned_levels=(1,))).learned_levels == (1,)


def test_unset_model_and_similarity_take_the_cards_defaults():
    name, sim, card = resolve_model(MatchParams())
    assert (name, sim) == ("fusion", "fused") and card is not None and card.default_learned_levels == (0,)
    assert config_for(MatchParams()).learned_levels == (0,)
    assert resolve(MatchParams()).deprecated is None


@pytest.mark.parametrize("similarity", [None, "fused"])
def test_the_old_spelling_of_the_default_runs_it_and_says_so(similarity):
    """``msaff`` alone and ``msaff`` with ``fused`` named the fusion before it had a card of its
    own: both run the fusion model, with a note that names the new spelling; ``msaff`` with
    ``cosine`` is the network, with no note."""
    old = resolve(MatchParams(model="msaff", similarity=similarity))
    assert (old.model, old.similarity, old.card.name if old.card else None) == ("fusion", "fused", "fusion")
    assert old.deprecated and "old spelling of model fusion" in old.deprecated and "no msaff network" in old.deprecated
    assert ("will mean similarity cosine" in old.deprecated) == (similarity is None)
    assert config_for(MatchParams(model="msaff", similarity=similarity)) == config_for(MatchParams())
    net = resolve(MatchParams(model="msaff", similarity="cosine"))
    assert (net.model, net.similarity, net.deprecated) == ("msaff", "cosine", None)


def test_a_similarity_the_model_lacks_names_the_field(tmp_path, monkeypatch):
    from service.inference import registry

    def without_fusion(card: dict) -> None:
        card.pop("moved")
        card.pop("default_similarity", None)  # a card may not name as its default what it lacks

    monkeypatch.setenv("DEEPSIM_MODELS_DIR", str(_models_copy(tmp_path, without_fusion)))
    assert "fused" not in registry.get("msaff").similarities
    with pytest.raises(RequestError) as info:
        resolve_model(MatchParams(model="msaff", similarity="fused"))
    assert info.value.field == "similarity" and "does not ship the fused similarity" in str(info.value)


def test_int8_is_refused_where_the_fusion_runs_no_feature_graph(tmp_path, monkeypatch):
    """A fusion that reads no cosine runs no feature graph, so int8 would be a silent no-op: the
    request is refused on its precision field, spelt either way; a fusion that reads the cosine
    (in its feature model's card) accepts int8."""
    from service.inference import registry

    for spelt in (MatchParams(model="fusion", precision="int8"), MatchParams(model="msaff", precision="int8")):
        with pytest.raises(RequestError) as info:
            resolve_model(spelt)
        assert info.value.field == "precision" and "runs no feature graph" in str(info.value)
    assert registry.get("fusion").precisions_for("fused") == ["fp32"]

    def reading(card: dict) -> None:  # the classifier as msaff's own, reading its cosine
        fusion = json.loads((registry.models_dir() / "fusion.card.json").read_text())
        card.pop("moved")
        card["fusion"] = {**fusion["fusion"], "cosine": True}
        card["files"]["fusion.onnx"] = fusion["files"]["fusion.onnx"]

    monkeypatch.setenv("DEEPSIM_MODELS_DIR", str(_models_copy(tmp_path, reading)))
    assert registry.get("msaff").precisions_for("fused") == ["fp32", "int8"]
    assert resolve_model(MatchParams(model="msaff", similarity="cosine", precision="int8"))[1] == "cosine"
    assert resolve_model(MatchParams(model="msaff", similarity="fused", precision="int8"))[:2] == ("msaff", "fused")


def test_penalty_overrides_reach_ncc_and_learned_levels():
    cfg = MatchConfig(p1=0.25, p2=2.0, p2_mode="constant")
    ncc = level_penalties(cfg, "ncc", ZeroMeanNCC(3))
    assert (ncc.p1, ncc.p2, ncc.adaptive) == (0.25, 2.0, False)
    assert ncc.alpha == pytest.approx(NCC_PENALTIES.alpha * 2.0 / NCC_PENALTIES.p2)  # edge shape kept

    class Learned(ZeroMeanNCC):
        tuned_penalties = {"p1": 0.05, "p2": 0.5, "adaptive": True, "alpha": 0.05, "beta": 0.1, "gamma": 0.1}

    learned = level_penalties(dataclasses.replace(cfg, p2=None), "msaff", Learned(3))
    assert (learned.p1, learned.p2, learned.adaptive, learned.gamma) == (0.25, 0.5, False, 0.1)


def test_run_match_refuses_a_range_wider_than_the_image_naming_the_field(small_pair, tmp_path):
    req = MatchRequest(
        left=str(small_pair["left"]),
        right=str(small_pair["right"]),
        out_dir=str(tmp_path / "o"),
        disp_min=-60,
        disp_max=60,
        model="ncc",
    )
    with pytest.raises(RequestError) as info:
        run_match(req)
    assert info.value.field == "disp_max" and "wider than the image" in str(info.value)
    assert not (tmp_path / "o").exists()
