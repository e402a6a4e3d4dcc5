"""The registry reads a models folder's cards once, and again when a card file changes."""

import json
import shutil

from service.inference import registry


def test_cards_are_read_once_and_again_when_a_card_changes(tmp_path, monkeypatch):
    for f in registry.models_dir().glob("fusion*"):
        shutil.copy(f, tmp_path / f.name)
    reads = []
    real = registry._read_cards
    monkeypatch.setattr(registry, "_read_cards", lambda root, paths: (reads.append(root), real(root, paths))[1])
    first = registry.get("fusion", tmp_path)
    assert registry.get("fusion", tmp_path) is first and registry.default_model(tmp_path) == "fusion"
    assert len(reads) == 1
    card = tmp_path / "fusion.card.json"
    doc = json.loads(card.read_text())
    doc["default"] = False
    card.write_text(json.dumps(doc))
    assert registry.default_model(tmp_path) == "ncc" and len(reads) == 2
    (tmp_path / "fusion.card.json").unlink()
    assert registry.discover(tmp_path) == {} and len(reads) == 3
