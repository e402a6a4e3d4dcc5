"""The plan step: every refusal comes from one table, each is made in one place, and the plan
says what will run, as JSON."""

import json
import re
import shutil
from pathlib import Path

import imagecodecs
import numpy as np
import pytest

from service.core.refusals import REFUSALS, Refused
from service.core.request import MatchParams, RequestError
from service.pipeline import memory
from service.plan import Limits, check_pair, plan, plan_files

ROOT = Path(__file__).resolve().parents[1]
SHAPE = (120, 160)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """PNG files: a textured pair, a pair of another size, a 16-bit right image, masks."""
    d = tmp_path_factory.mktemp("plan")
    rng = np.random.default_rng(0)
    out = {}
    for name, arr in {
        "left": rng.integers(0, 255, SHAPE, dtype=np.uint8),
        "right": rng.integers(0, 255, SHAPE, dtype=np.uint8),
        "small": rng.integers(0, 255, (50, 70), dtype=np.uint8),
        "right16": rng.integers(0, 60000, SHAPE, dtype=np.uint16),
        "zero_mask": np.zeros(SHAPE, np.uint8),
    }.items():
        path = d / f"{name}.png"
        path.write_bytes(imagecodecs.png_encode(arr))
        out[name] = path
    (d / "text.png").write_text("not an image\n")
    out["text"] = d / "text.png"
    return out


def _pair(files, **more):
    return {"left": files["left"], "right": files["right"], **more}


def _data_step(files, right: str = "right", left_mask: str | None = None):
    from service.run import read_pair

    read_pair(files["left"], files[right], files[left_mask] if left_mask else None)


def _without_int8(tmp_path: Path, monkeypatch) -> None:
    """A models folder whose msaff ships no int8 graph."""
    from service.inference import registry

    for f in [*registry.models_dir().glob("msaff*"), *registry.models_dir().glob("fusion*")]:
        shutil.copy(f, tmp_path / f.name)
    card_path = tmp_path / "msaff.card.json"
    card = json.loads(card_path.read_text())
    card.pop("int8", None)
    card["files"].pop("msaff-int8.onnx")
    (tmp_path / "msaff-int8.onnx").unlink()
    card_path.write_text(json.dumps(card))
    monkeypatch.setenv("DEEPSIM_MODELS_DIR", str(tmp_path))


#: one request that each refusal of the table refuses: (callable, the field it must name)
EXAMPLES = {
    "range-pair": (lambda f, t, m: MatchParams.parse({"disp_min": "3"}), "disp_max"),
    "range-order": (lambda f, t, m: MatchParams.parse({"disp_min": 5, "disp_max": -5}), "disp_min"),
    "range-outside": (lambda f, t, m: plan(MatchParams(disp_min=-160, disp_max=0, model="ncc"), SHAPE), "disp_min"),
    "range-too-wide": (lambda f, t, m: plan(MatchParams(disp_min=-80, disp_max=80, model="ncc"), SHAPE), "disp_max"),
    "unknown-model": (lambda f, t, m: plan(MatchParams(model="nope"), SHAPE), "model"),
    "similarity-not-shipped": (
        lambda f, t, m: plan(MatchParams(model="fusion", similarity="cosine"), SHAPE),
        "similarity",
    ),
    "precision-not-shipped": (
        lambda f, t, m: (
            _without_int8(t, m),
            plan(MatchParams(model="msaff", similarity="cosine", precision="int8"), SHAPE),
        ),
        "precision",
    ),
    "precision-without-graph": (lambda f, t, m: plan(MatchParams(model="ncc", precision="int8"), SHAPE), "precision"),
    "image-too-small": (lambda f, t, m: plan(MatchParams(model="ncc"), (6, 40)), "left"),
    "too-many-levels": (lambda f, t, m: plan(MatchParams(model="ncc", levels=6), SHAPE), "levels"),
    "learned-level-outside": (
        lambda f, t, m: plan(MatchParams(model="msaff", similarity="cosine", levels=1, learned_levels=(0, 3)), SHAPE),
        "learned_levels",
    ),
    "too-much-memory": (lambda f, t, m: plan(MatchParams(), SHAPE, limits=Limits(memory_mb=10)), None),
    "not-an-image": (lambda f, t, m: plan_files(MatchParams(), _pair(f, left_mask=f["text"])), "left_mask"),
    "image-too-large": (lambda f, t, m: plan_files(MatchParams(), _pair(f), limits=Limits(max_pixels=1000)), "left"),
    "size-mismatch": (lambda f, t, m: plan_files(MatchParams(), {"left": f["left"], "right": f["small"]}), "right"),
    "mask-size": (lambda f, t, m: plan_files(MatchParams(), _pair(f, right_mask=f["small"])), "right_mask"),
    "sample-type-mismatch": (lambda f, t, m: _data_step(f, right="right16"), "right"),
    "no-valid-pixel": (lambda f, t, m: _data_step(f, left_mask="zero_mask"), "left"),
}


def test_every_refusal_of_the_table_has_an_example():
    assert set(EXAMPLES) == set(REFUSALS)


@pytest.mark.parametrize("code", list(REFUSALS))
def test_each_refusal_is_made_as_the_table_says(code, files, tmp_path, monkeypatch):
    example, field = EXAMPLES[code]
    with pytest.raises(RequestError) as info:
        example(files, tmp_path, monkeypatch)
    refusal = REFUSALS[code]
    assert info.value.code == code, (info.value.code, str(info.value))
    assert info.value.field == field and (field in refusal.fields or not refusal.fields)
    if isinstance(info.value, Refused):
        assert info.value.status == refusal.status
    else:  # the schema's, before any plan: a 422 through the API's validation handler
        assert refusal.step == "schema" and refusal.status == 422


def test_a_refusal_names_only_its_own_fields():
    with pytest.raises(ValueError, match="not one of its fields"):
        Refused("range-order", "model", "x")
    with pytest.raises(KeyError):
        Refused("no-such-refusal", None, "x")


def _refusals_made_in(path: Path) -> list[str]:
    text = path.read_text()
    made = re.findall(r'Refused\(\s*"([a-z0-9-]+)"', text)
    made += [k.replace("_", "-") for k in re.findall(r'PydanticCustomError\(\s*"(range_[a-z]+)"', text)]
    return made


def test_each_refusal_is_made_in_one_module_only():
    """Every code of the table is raised by exactly one module of the service, and no module
    raises a code that the table lacks (a check written twice shows as two modules)."""
    where: dict[str, set[str]] = {}
    for path in (ROOT / "service").rglob("*.py"):
        if path.name == "refusals.py":
            continue
        for code in _refusals_made_in(path):
            where.setdefault(code, set()).add(str(path.relative_to(ROOT)))
    assert set(where) == set(REFUSALS), set(where) ^ set(REFUSALS)
    assert {c: m for c, m in where.items() if len(m) > 1} == {}


def test_the_plan_is_strict_json_and_says_what_runs():
    p = plan(MatchParams(), (300, 400))
    d = json.loads(json.dumps(p.as_dict(), allow_nan=False))
    assert (d["model"], d["similarity"], d["feature_graph"], d["precision"]) == ("fusion", "fused", False, None)
    assert [lv["cost"] for lv in d["levels"]] == ["ncc:3x3", "ncc:3x3", "fusion/fused"]
    assert (d["disp_min"], d["disp_max"], d["range_given"]) == (-50, 50, False)
    expected = memory.estimate((300, 400), -50, 50, p.config).as_dict()
    assert d["estimate"] == expected and d["config"]["model"] == "fusion"
    net = plan(MatchParams(model="msaff", similarity="cosine", precision="int8", disp_min=-8, disp_max=8), (300, 400))
    assert net.feature_graph and net.precision == "int8" and net.levels[-1].cost == "msaff/cosine/int8"
    assert net.range_given and (net.disp_min, net.disp_max) == (-8, 8)


def test_options_that_change_nothing_are_reported_as_ignored():
    p = plan(MatchParams(model="ncc", similarity="mlp", learned_levels=(0,)), SHAPE)
    assert set(p.ignored) == {"similarity", "learned_levels"} and p.similarity is None
    assert plan(MatchParams(model="ncc"), SHAPE).ignored == {}


def test_the_old_spelling_is_planned_as_the_model_it_moved_to():
    p = plan(MatchParams(model="msaff", similarity="fused"), SHAPE)
    assert p.model == "fusion" and "old spelling of model fusion" in (p.deprecated or "")


def test_the_data_step_passes_a_good_pair(files):
    left = np.zeros(SHAPE, np.uint8)
    check_pair(left, left, np.ones(SHAPE, bool), np.ones(SHAPE, bool))
    assert plan_files(MatchParams(model="ncc"), _pair(files)).shape == SHAPE


def test_the_service_docs_list_the_table():
    """docs/service.md's table of refusals is the table: each code once, with its status."""
    text = (ROOT / "docs" / "service.md").read_text()
    rows = dict(re.findall(r"^\| `([a-z0-9-]+)` \| \w+ \| [^|]+ \| (\d+) \|", text, flags=re.M))
    assert rows == {code: str(r.status) for code, r in REFUSALS.items()}
