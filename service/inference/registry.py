"""The shipped models: one ``<name>.card.json`` per model, naming its ONNX graphs and their
SHA-256. A graph whose checksum differs from its card is refused.

Where they are: ``DEEPSIM_MODELS_DIR`` when set, else the installed ``deepsim_models`` package
(``models/`` of the source tree, carried by the wheel). A folder that does not exist is an
error naming where it looked; ``ncc`` alone needs no models."""

from __future__ import annotations

import importlib.util
import os
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

from service.errors import InputError
from service.inference import card as card_schema
from service.inference.card import sha256_file

#: ``models/`` of a source checkout run without installing (no ``deepsim_models`` package)
SOURCE_DIR = Path(__file__).resolve().parents[2] / "models"


class ModelError(InputError):
    """A model that cannot be used: unknown name, missing file, checksum mismatch."""

    #: the request field at fault
    field = "model"
    #: a fault of the installation (folder, card, graph), not of the request that named it
    server_side = False


class ModelsBroken(ModelError):
    """The models folder, a card or a graph is missing or damaged: the server's configuration is
    at fault (HTTP 500, never the client's 422; the command line still exits 2 and names it)."""

    server_side = True


@dataclass(frozen=True)
class ModelCard:
    name: str
    architecture: str
    #: the feature network's graph; None for a fusion card (architecture ``fusion``)
    features: Path | None
    mlp: Path | None
    sha256: dict[str, str]
    metadata: dict = field(default_factory=dict)
    card: dict = field(default_factory=dict)
    #: the statically quantised feature extractor (QDQ int8), when shipped
    int8: Path | None = None
    #: the MLP split at its first layer: per-pixel embedding (left and right halves) and the rest
    mlp_embed: Path | None = None
    mlp_head: Path | None = None
    #: the cost-fusion classifier (``similarity fused``), when shipped
    fusion: Path | None = None
    #: similarities that are now models of their own (the card's ``moved``: similarity -> model)
    moved: dict[str, str] = field(default_factory=dict)

    @property
    def is_fusion(self) -> bool:
        """A fusion card: hand-crafted costs fused by a classifier, no feature network."""
        return self.architecture == card_schema.FUSION_ARCHITECTURE

    @property
    def features_sha256(self) -> str | None:
        """The SHA-256 (hex) the card records for its feature graph (None without one)."""
        return self.sha256.get(self.features.name) if self.features else None

    def graphs(self) -> list[Path]:
        """Every ONNX graph of the model."""
        return [p for p in (self.features, self.mlp, self.int8, self.mlp_embed, self.mlp_head, self.fusion) if p]

    @property
    def similarities(self) -> list[str]:
        """The similarities this model offers: fused for a fusion card; else cosine, and mlp and
        fused when shipped."""
        if self.is_fusion:
            return ["fused"]
        return ["cosine"] + (["mlp"] if self.mlp else []) + (["fused"] if self.fusion else [])

    @property
    def runs_by_similarity(self) -> dict[str, dict[str, list[str]]]:
        """``runs`` (at fp32) of every similarity the model offers."""
        return {sim: self.runs(sim) for sim in self.similarities}

    def runs(self, similarity: str, precision: str = "fp32") -> dict[str, list[str]]:
        """What a match with ``similarity`` runs at the learned levels: ``costs`` (the fused
        experts, the cosine or the MLP) and ``networks`` (the ONNX graphs, with their role)."""
        if similarity == "fused":
            entry = self.card.get("fusion") or {}
            graphs = [f"{self.fusion.name if self.fusion else '?'} (classifier, {entry.get('members', 1)} member(s))"]
            if self.fusion_reads_features:
                graphs.insert(0, f"{self.features_for(precision).name} (features)")
            return {"costs": card_schema.fusion_experts(entry), "networks": graphs}
        feats = [f"{self.features_for(precision).name} (features)"] if self.features is not None else []
        if similarity == "mlp":
            return {"costs": ["mlp"], "networks": feats + [f"{self.mlp.name if self.mlp else '?'} (decision MLP)"]}
        return {"costs": ["cosine"], "networks": feats}

    @property
    def precisions(self) -> list[str]:
        """The feature graphs shipped: fp32, and int8 when quantised."""
        return ["fp32"] + (["int8"] if self.int8 else [])

    @property
    def fusion_reads_features(self) -> bool:
        """Whether the fusion classifier reads the feature network's cosine (the card's
        ``fusion.cosine``, true when unset); without it ``fused`` runs no feature graph."""
        return not self.is_fusion and bool((self.card.get("fusion") or {}).get("cosine", True))

    def runs_features(self, similarity: str) -> bool:
        """Whether ``similarity`` runs the feature network: the cosine and the MLP do, a fusion
        only when its classifier reads the cosine (``fusion_reads_features``)."""
        if similarity == "fused":
            return self.fusion_reads_features
        return self.features is not None

    def precisions_for(self, similarity: str) -> list[str]:
        """The feature-graph precisions that change ``similarity``: fp32 only where it runs no
        feature graph (int8 would be a no-op), else ``precisions``."""
        return self.precisions if self.runs_features(similarity) else ["fp32"]

    @property
    def default_similarity(self) -> str:
        """The similarity the card names as its default (``default_similarity``), else cosine."""
        return str(self.card.get("default_similarity", "cosine"))

    @property
    def default_learned_levels(self) -> tuple[int, ...] | None:
        """The learned levels the card names as its default (``default_learned_levels``), else
        None (the paper's split)."""
        levels = self.card.get("default_learned_levels")
        return tuple(int(v) for v in levels) if levels is not None else None

    def features_for(self, precision: str) -> Path:
        """The feature graph for ``precision`` fp32 or int8; ModelError if not shipped."""
        if self.features is None:
            raise ModelError(f"model {self.name!r} runs no feature network; use precision fp32")
        if precision == "fp32":
            return self.features
        if precision == "int8":
            if self.int8 is None:
                raise ModelError(f"model {self.name!r} ships no int8 graph; use precision fp32")
            return self.int8
        raise ModelError(f"unknown precision {precision!r}; choose fp32 or int8")

    @property
    def multiple(self) -> int:
        return int(self.metadata.get("multiple", 8))

    def occlusion_similarity(self, similarity: str) -> float | None:
        """The occlusion threshold calibrated for ``similarity`` (the card's ``occlusion`` entry),
        or None when the card has none."""
        entry = (self.card.get("occlusion") or {}).get(similarity)
        return None if not entry else float(entry["threshold"])

    def sgm_penalties(self, similarity: str) -> dict | None:
        """The SGM penalties tuned for this model's ``similarity`` (the card's ``sgm`` entry:
        p1, p2, adaptive, alpha, beta, gamma in cost units, checked by the card schema), or
        None when the card has none."""
        entry = (self.card.get("sgm") or {}).get(similarity)
        return dict(entry["penalties"]) if entry else None


def no_feature_graph(name: str, precision: str) -> ModelError:
    """The refusal of a feature-graph ``precision`` for a fusion of model ``name`` that reads no
    cosine, and so runs no feature graph."""
    return ModelError(
        f"the fused similarity of model {name!r} runs no feature graph (its classifier reads no cosine), "
        f"so precision {precision} would change nothing; use precision fp32"
    )


def models_dir() -> Path:
    """``DEEPSIM_MODELS_DIR``, else the installed models package, else the source tree's models/."""
    env = os.environ.get("DEEPSIM_MODELS_DIR")
    if env:
        return Path(env)
    spec = importlib.util.find_spec("deepsim_models")
    if spec is not None and spec.submodule_search_locations:
        return Path(next(iter(spec.submodule_search_locations)))
    return SOURCE_DIR


def _where(root: Path) -> str:
    if os.environ.get("DEEPSIM_MODELS_DIR"):
        how = "DEEPSIM_MODELS_DIR"
    elif root == SOURCE_DIR:
        how = "the source tree; deepsim_models is not installed"
    else:
        how = "the installed deepsim_models package"
    return f"{root} (from {how})"


#: the cards read per models folder, with the folder's state they were read at (``_state``)
_READ: dict[Path, tuple[tuple, dict[str, ModelCard]]] = {}


def _state(paths: list[Path]) -> tuple:
    """What the cards of a folder were read from: each card file's name, size and mtime."""
    out = []
    for p in paths:
        st = p.stat()
        out.append((p.name, st.st_size, st.st_mtime_ns))
    return tuple(out)


def discover(directory: str | Path | None = None) -> dict[str, ModelCard]:
    """All model cards in ``directory`` (default: ``models_dir()``); ModelError when the folder
    does not exist. The cards are read once per folder and read again when a card file is
    added, removed or changed (a match asks for its model at every level)."""
    root = Path(directory) if directory else models_dir()
    if not root.is_dir():
        raise ModelsBroken(
            f"no models folder at {_where(root) if directory is None else root}; set DEEPSIM_MODELS_DIR "
            "to a folder of model cards, or use --model ncc"
        )
    paths = sorted(root.glob("*.card.json"))
    try:
        state = _state(paths)
    except OSError:  # a card removed while listing: read what is there now
        state = None
    held = _READ.get(root.resolve())
    if state is not None and held is not None and held[0] == state:
        return dict(held[1])
    cards = _read_cards(root, paths)
    if state is not None:
        _READ[root.resolve()] = (state, cards)
    return dict(cards)


def _read_cards(root: Path, paths: list[Path]) -> dict[str, ModelCard]:
    out: dict[str, ModelCard] = {}
    for path in paths:
        try:
            doc = card_schema.load(path)
        except card_schema.CardError as exc:
            raise ModelsBroken(f"model card {exc}") from None
        files = doc.files
        split = doc.mlp_split
        fusion = doc.fusion.file if doc.fusion else None
        others = (doc.int8, fusion, *((split.embed, split.head) if split else ()))
        feats = [f for f in files if not f.endswith("-mlp.onnx") and f not in others]
        mlps = [f for f in files if f.endswith("-mlp.onnx")]
        is_fusion = doc.architecture == card_schema.FUSION_ARCHITECTURE
        if not feats and not is_fusion:
            raise ModelsBroken(f"model card {path.name}: it lists no feature graph")
        loaded = ModelCard(
            name=doc.name,
            architecture=doc.architecture or doc.name,
            features=root / feats[0] if feats and not is_fusion else None,
            mlp=root / mlps[0] if mlps else None,
            sha256={f: v.sha256 for f, v in files.items()},
            metadata=doc.metadata,
            card=doc.model_dump(mode="json", exclude_none=True),
            int8=root / doc.int8 if doc.int8 else None,
            mlp_embed=root / split.embed if split else None,
            mlp_head=root / split.head if split else None,
            fusion=root / fusion if fusion else None,
            moved=dict(doc.moved),
        )
        offered = [*loaded.similarities, *loaded.moved]
        if doc.default_similarity is not None and doc.default_similarity not in offered:
            raise ModelsBroken(
                f"model card {path.name}: default_similarity {doc.default_similarity!r} is not a similarity "
                f"it ships ({', '.join(loaded.similarities)})"
            )
        if clash := sorted(set(loaded.moved) & set(loaded.similarities)):
            raise ModelsBroken(f"model card {path.name}: similarity {clash[0]} is both shipped and moved")
        out[doc.name] = loaded
    return out


@lru_cache(maxsize=16)
def _verified(path: str, size: int, mtime: float, expected: str) -> bool:
    return sha256_file(path) == expected


def verify(card: ModelCard) -> None:
    """Check every graph of the card against its SHA-256; raise ModelError on any mismatch."""
    for path in card.graphs():
        if not path.is_file():
            raise ModelsBroken(f"model {card.name!r}: file {path.name} is missing")
        st = path.stat()
        if not _verified(str(path), st.st_size, st.st_mtime, card.sha256[path.name]):
            raise ModelsBroken(
                f"model {card.name!r}: {path.name} does not match the SHA-256 of its card; refusing to load it"
            )


def get(name: str, directory: str | Path | None = None) -> ModelCard:
    cards = discover(directory)
    if name not in cards:
        known = ", ".join(["ncc", *sorted(cards)])
        # no folder named: the message reaches HTTP clients (deepsim models says where it looked)
        raise ModelError(f"unknown model {name!r}; available: {known}")
    card = cards[name]
    verify(card)
    return card


def default_model(directory: str | Path | None = None) -> str:
    """The shipped model marked ``"default": true`` in its card, else ``ncc`` (the hand-crafted
    baseline). A card becomes the default only when its pipeline beats NCC on held-out pairs."""
    return _default_of(discover(directory))


def _default_of(cards: dict[str, ModelCard]) -> str:
    return next((name for name, card in cards.items() if card.card.get("default")), "ncc")


def report(directory: str | Path | None = None) -> dict:
    """Every model of the folder with each graph's SHA-256 recomputed against its card:
    ``{"folder", "default", "models": [{"name", "default", "architecture", "similarities",
    "precisions", "runs", "moved", "ok", "files": [{"file", "sha256", "bytes", "ok", "problem"}]}]}``;
    ``runs`` gives, per similarity, the costs and networks a match runs (``ModelCard.runs``)."""
    root = Path(directory) if directory else models_dir()
    cards = discover(directory)
    default = _default_of(cards)
    models = []
    for name, card in cards.items():
        files: list[dict[str, Any]] = []
        for path in card.graphs():
            expected = card.sha256[path.name]
            if not path.is_file():
                files.append({"file": path.name, "sha256": expected, "bytes": None, "ok": False, "problem": "missing"})
                continue
            actual = sha256_file(path)
            problem = None if actual == expected else f"SHA-256 is {actual}, the card says {expected}"
            files.append(
                {
                    "file": path.name,
                    "sha256": expected,
                    "bytes": path.stat().st_size,
                    "ok": problem is None,
                    "problem": problem,
                }
            )
        models.append(
            {
                "name": name,
                "default": name == default,
                "architecture": card.architecture,
                "similarities": card.similarities,
                "precisions": card.precisions,
                "runs": card.runs_by_similarity,
                "moved": card.moved,
                "ok": all(f["ok"] for f in files),
                "files": files,
            }
        )
    return {"folder": str(root), "default": default, "models": models}
