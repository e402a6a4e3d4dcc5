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


@dataclass
class ModelCard:
    name: str
    architecture: str
    features: Path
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

    @property
    def features_sha256(self) -> str | None:
        """The SHA-256 (hex) the card records for its feature graph."""
        return self.sha256.get(self.features.name)

    def graphs(self) -> list[Path]:
        """Every ONNX graph of the model."""
        return [self.features] + [p for p in (self.mlp, self.int8, self.mlp_embed, self.mlp_head, self.fusion) if p]

    @property
    def similarities(self) -> list[str]:
        """The similarities this model offers: cosine, and mlp and fused when shipped."""
        return ["cosine"] + (["mlp"] if self.mlp else []) + (["fused"] if self.fusion else [])

    @property
    def precisions(self) -> list[str]:
        """The feature graphs shipped: fp32, and int8 when quantised."""
        return ["fp32"] + (["int8"] if self.int8 else [])

    @property
    def fusion_reads_features(self) -> bool:
        """Whether the fusion classifier reads the feature network's cosine (the card's
        ``fusion.cosine``, true when unset); without it ``fused`` runs no feature graph."""
        return bool((self.card.get("fusion") or {}).get("cosine", True))

    def precisions_for(self, similarity: str) -> list[str]:
        """The feature-graph precisions that change ``similarity``: fp32 only for a fusion that
        runs no feature graph (int8 would be a no-op), else ``precisions``."""
        if similarity == "fused" and not self.fusion_reads_features:
            return ["fp32"]
        return self.precisions

    def check_precision(self, similarity: str, precision: str) -> None:
        """ModelError unless ``precision`` is shipped (``features_for``) and changes ``similarity``
        (``precisions_for``)."""
        self.features_for(precision)
        if precision not in self.precisions_for(similarity):
            raise no_feature_graph(self.name, precision)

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

    @property
    def receptive_field(self) -> int:
        return int(self.metadata.get("receptive_field_px", 170))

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


def discover(directory: str | Path | None = None) -> dict[str, ModelCard]:
    """All model cards in ``directory`` (default: ``models_dir()``); ModelError when the folder
    does not exist."""
    root = Path(directory) if directory else models_dir()
    if not root.is_dir():
        raise ModelError(
            f"no models folder at {_where(root) if directory is None else root}; set DEEPSIM_MODELS_DIR "
            "to a folder of model cards, or use --model ncc"
        )
    out: dict[str, ModelCard] = {}
    for path in sorted(root.glob("*.card.json")):
        try:
            doc = card_schema.load(path)
        except card_schema.CardError as exc:
            raise ModelError(f"model card {exc}") from None
        files = doc.files
        split = doc.mlp_split
        fusion = doc.fusion.file if doc.fusion else None
        others = (doc.int8, fusion, *((split.embed, split.head) if split else ()))
        feats = [f for f in files if not f.endswith("-mlp.onnx") and f not in others]
        mlps = [f for f in files if f.endswith("-mlp.onnx")]
        if not feats:
            raise ModelError(f"model card {path.name}: it lists no feature graph")
        loaded = ModelCard(
            name=doc.name,
            architecture=doc.architecture or doc.name,
            features=root / feats[0],
            mlp=root / mlps[0] if mlps else None,
            sha256={f: v.sha256 for f, v in files.items()},
            metadata=doc.metadata,
            card=doc.model_dump(mode="json", exclude_none=True),
            int8=root / doc.int8 if doc.int8 else None,
            mlp_embed=root / split.embed if split else None,
            mlp_head=root / split.head if split else None,
            fusion=root / fusion if fusion else None,
        )
        if doc.default_similarity is not None and doc.default_similarity not in loaded.similarities:
            raise ModelError(
                f"model card {path.name}: default_similarity {doc.default_similarity!r} is not a similarity "
                f"it ships ({', '.join(loaded.similarities)})"
            )
        out[doc.name] = loaded
    return out


@lru_cache(maxsize=16)
def _verified(path: str, size: int, mtime: float, expected: str) -> bool:
    return sha256_file(path) == expected


def verify(card: ModelCard) -> None:
    """Check every graph of the card against its SHA-256; raise ModelError on any mismatch."""
    for path in card.graphs():
        if not path.is_file():
            raise ModelError(f"model {card.name!r}: file {path.name} is missing")
        st = path.stat()
        if not _verified(str(path), st.st_size, st.st_mtime, card.sha256[path.name]):
            raise ModelError(
                f"model {card.name!r}: {path.name} does not match the SHA-256 of its card; refusing to load it"
            )


def get(name: str, directory: str | Path | None = None) -> ModelCard:
    cards = discover(directory)
    if name not in cards:
        known = ", ".join(["ncc", *sorted(cards)])
        root = Path(directory) if directory else models_dir()
        raise ModelError(f"unknown model {name!r}; available: {known} (model cards in {root})")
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
    "precisions", "ok", "files": [{"file", "sha256", "bytes", "ok", "problem"}]}]}``."""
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
                "ok": all(f["ok"] for f in files),
                "files": files,
            }
        )
    return {"folder": str(root), "default": default, "models": models}
