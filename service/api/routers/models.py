"""The models a request may name."""

from __future__ import annotations

from fastapi import APIRouter

from service.api.schemas import ModelInfo, ModelList
from service.inference import registry

router = APIRouter(tags=["models"])


@router.get("/v1/models", response_model=ModelList, summary="shipped models with their SHA-256 and metadata")
def list_models() -> ModelList:
    cards = registry.discover()
    default = registry.default_model()
    models = [
        ModelInfo(
            name="ncc",
            architecture="zero-mean NCC (hand-crafted baseline)",
            default=default == "ncc",
            similarities=["cosine"],
            runs={"cosine": {"costs": ["ncc"], "networks": []}},
        )
    ]
    for name, card in cards.items():
        models.append(
            ModelInfo(
                name=name,
                architecture=card.architecture,
                default=name == default,
                similarities=card.similarities,
                default_similarity=card.default_similarity,
                precisions=card.precisions,
                sha256=card.sha256,
                metadata=card.metadata,
                runs=card.runs_by_similarity,
                moved=card.moved,
            )
        )
    return ModelList(models=models, default=default)
