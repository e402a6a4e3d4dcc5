"""``deepsim models``: the installed models with their SHA-256, checked; a missing folder or a
damaged graph is an error that says where and which."""

import json
import shutil

import pytest

from service.cli import main
from service.inference import registry


def _report(capsys) -> tuple[int, dict]:
    rc = main(["models", "--json"])
    return rc, json.loads(capsys.readouterr().out)


def test_lists_the_shipped_models(capsys):
    rc, rep = _report(capsys)
    assert rc == 0
    assert rep["folder"] == str(registry.models_dir())
    msaff = next(m for m in rep["models"] if m["name"] == "msaff")
    assert msaff["ok"] and msaff["similarities"] == ["cosine", "mlp"] and msaff["precisions"] == ["fp32", "int8"]
    assert msaff["moved"] == {"fused": "fusion"} and not msaff["default"]
    assert msaff["runs"]["cosine"] == {"costs": ["cosine"], "networks": ["msaff.onnx (features)"]}
    card = registry.get("msaff")
    assert {f["file"]: f["sha256"] for f in msaff["files"]} == {p.name: card.sha256[p.name] for p in card.graphs()}
    # the default says what runs in it: the experts and the classifier, no feature network
    fusion = next(m for m in rep["models"] if m["name"] == "fusion")
    assert fusion["ok"] and fusion["default"] and rep["default"] == "fusion"
    assert fusion["similarities"] == ["fused"] and fusion["precisions"] == ["fp32"]
    runs = fusion["runs"]["fused"]
    assert runs["costs"] == ["ncc3", "census5", "bt", "sgm-ncc3", "sgm-census5"]
    assert runs["networks"] == ["fusion.onnx (classifier, 3 member(s))"]
    assert main(["models"]) == 0
    out = capsys.readouterr().out
    assert "msaff" in out and "fused: moved to model fusion" in out and "costs ncc3, census5, bt" in out


def test_damaged_graph_fails_the_check(tmp_path, monkeypatch, capsys):
    shutil.copytree(registry.models_dir(), tmp_path / "m", ignore=shutil.ignore_patterns("__pycache__", "*.py"))
    graph = tmp_path / "m" / "fusion.onnx"
    graph.write_bytes(graph.read_bytes()[:-1] + b"\0")
    monkeypatch.setenv("DEEPSIM_MODELS_DIR", str(tmp_path / "m"))
    rc, rep = _report(capsys)
    assert rc == 1
    bad = [f for m in rep["models"] for f in m["files"] if not f["ok"]]
    assert [f["file"] for f in bad] == ["fusion.onnx"] and "SHA-256" in bad[0]["problem"]
    assert main(["models"]) == 1
    assert "FAILED" in capsys.readouterr().out


@pytest.mark.parametrize("command", [["models"], ["match", "l.png", "r.png", "--model", "msaff", "--out"]])
def test_missing_folder_names_where_it_looked(tmp_path, monkeypatch, capsys, command):
    command = [*command, str(tmp_path / "o")] if command[0] == "match" else command
    missing = tmp_path / "no-such-folder"
    monkeypatch.setenv("DEEPSIM_MODELS_DIR", str(missing))
    assert main(command) == 2
    err = capsys.readouterr().err
    assert f"no models folder at {missing} (from DEEPSIM_MODELS_DIR)" in err, err
    assert "available: ncc" not in err
