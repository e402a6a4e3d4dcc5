"""The model card: ``models/<name>.card.json``, one schema for the registry that reads it and for
the tools that write it (``training export``, ``training quantize``, ``training fuse``,
``benchmarks.tune_penalties``, ``benchmarks.calibrate_occlusion``).

Known entries are typed and checked; entries a tool adds that the schema does not know are
kept as they are (``extra="allow"``), so a card round-trips through ``load`` and ``save``.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

#: the architecture of a card that holds a fusion classifier and no feature network
FUSION_ARCHITECTURE = "fusion"


def fusion_experts(fusion: dict[str, Any]) -> list[str]:
    """The costs a fusion entry of a card fuses, in the classifier's input order: zero-mean NCC
    windows (``ncc3``), census windows (``census5``), Birchfield-Tomasi (``bt``), the SGM
    aggregations of some of them (``sgm-ncc3``), and the feature network's cosine."""
    raw = [f"ncc{w}" for w in fusion.get("windows", [3])] + [f"census{w}" for w in fusion.get("census", [])]
    raw += ["bt"] if fusion.get("bt") else []
    out = raw + [f"sgm-{raw[i]}" for i in fusion.get("aggregated", [0])]
    cosine = bool(fusion.get("cosine", True))
    out += ["sgm-cosine"] if fusion.get("aggregate_cosine") and cosine else []
    return out + (["cosine"] if cosine else [])


class _Entry(BaseModel):
    model_config = ConfigDict(extra="allow")


class FileEntry(_Entry):
    """One graph of the model: its SHA-256 (hex) and size in bytes."""

    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    bytes: int = Field(ge=0)
    #: int8 for the statically quantised feature graph
    precision: str | None = None

    @classmethod
    def of(cls, path: Path, **extra: Any) -> FileEntry:
        """The entry of the file at ``path``: its SHA-256 and size, and ``extra`` fields."""
        return cls(sha256=sha256_file(path), bytes=path.stat().st_size, **extra)


class SplitEntry(_Entry):
    """The MLP split at its first layer: per-pixel embedding and the rest."""

    embed: str
    head: str


class PenaltiesEntry(_Entry):
    """SGM penalties tuned for one similarity, in cost units (``service.pipeline.sgm.Penalties``)."""

    model_config = ConfigDict(extra="forbid")
    p1: float = Field(ge=0)
    p2: float = Field(ge=0)
    adaptive: bool = False
    alpha: float = 0.05
    beta: float = 0.1
    gamma: float = 0.2
    edges: bool = False
    tau: float = 0.05
    q1: float = Field(default=2.0, ge=1)
    q2: float = Field(default=2.0, ge=1)
    vertical: float = Field(default=1.0, ge=1)


class SgmEntry(_Entry):
    penalties: PenaltiesEntry


class OcclusionEntry(_Entry):
    """The similarity under which a matched pixel counts as occluded."""

    threshold: float = Field(ge=0, le=1)


class FusionEntry(_Entry):
    """The cost-fusion classifier (``similarity fused``): its graph and its input spec."""

    file: str
    sgm_directions: int | None = None


class CardDocument(BaseModel):
    """A model card as stored."""

    model_config = ConfigDict(extra="allow")

    name: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
    architecture: str | None = None
    files: dict[str, FileEntry]
    #: the shipped model the CLI, the API and the batch client use when none is named
    default: bool = False
    default_similarity: str | None = None
    default_learned_levels: list[int] | None = None
    int8: str | None = None
    mlp_split: SplitEntry | None = None
    fusion: FusionEntry | None = None
    #: similarities of this model that are now models of their own (similarity -> model name):
    #: the old spelling ``--model NAME --similarity SIM`` runs that model, with a deprecation
    moved: dict[str, str] = Field(default_factory=dict)
    sgm: dict[str, SgmEntry] = Field(default_factory=dict)
    occlusion: dict[str, OcclusionEntry] = Field(default_factory=dict)
    metadata: dict[str, Any] = Field(default_factory=dict)
    parity_max_abs: dict[str, float] = Field(default_factory=dict)
    training: dict[str, Any] = Field(default_factory=dict)
    evaluation: dict[str, Any] | None = None

    @field_validator("default_learned_levels")
    @classmethod
    def _levels(cls, v: list[int] | None) -> list[int] | None:
        if v is not None and any(k < 0 for k in v):
            raise ValueError("levels are 0 (full resolution) or more")
        return v

    @model_validator(mode="after")
    def _fusion_card(self) -> CardDocument:
        if self.architecture == FUSION_ARCHITECTURE:
            if self.fusion is None:
                raise ValueError("a fusion card (architecture fusion) needs its fusion entry")
            if bool(getattr(self.fusion, "cosine", True)):
                raise ValueError(
                    "a fusion card runs no feature network, so its classifier cannot read a cosine "
                    "(fusion.cosine false); a fusion that reads one belongs in its feature model's card"
                )
            if set(self.files) != {self.fusion.file}:
                raise ValueError(f"a fusion card lists its classifier {self.fusion.file} and no other graph")
        return self

    def record_file(self, path: Path, **extra: Any) -> FileEntry:
        """Add (or refresh) ``path``'s entry: its SHA-256 and size, and ``extra`` fields."""
        entry = FileEntry.of(path, **extra)
        self.files[path.name] = entry
        return entry


class CardError(ValueError):
    """A card file that does not follow the schema."""


def load(path: str | Path) -> CardDocument:
    path = Path(path)
    try:
        return CardDocument.model_validate_json(path.read_bytes())
    except ValidationError as exc:
        where = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors()[:5])
        raise CardError(f"{path.name}: {where}") from None


def save(card: CardDocument, path: str | Path) -> None:
    """Write ``card`` as indented JSON: what was loaded, set or changed; no defaults added."""
    for name, info in CardDocument.model_fields.items():
        if getattr(card, name) != info.get_default(call_default_factory=True):
            card.model_fields_set.add(name)
    doc = card.model_dump(mode="json", exclude_unset=True)
    Path(path).write_text(json.dumps(doc, indent=2) + "\n")


def card_path(models_dir: str | Path, name: str) -> Path:
    return Path(models_dir) / f"{name}.card.json"


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
