"""The models a request may name."""

from __future__ import annotations

from fastapi import APIRouter

from service.api.schemas import ModelInfo, ModelList
from service.inference import registry
from service.run import SIMILARITIES

router = APIRouter(tags=["models"])


@router.get("/v1/models", response_model=ModelList, summary="shipped models with their SHA-256 and metadata")
def list_models() -> ModelList:
    cards = registry.discover()
    default = "ncc"
    models = [ModelInfo(name="ncc", architecture="zero-mean NCC (hand-crafted baseline)", default=True,
                        similarities=["cosine"])]
    for name, card in cards.items():
        models.append(ModelInfo(
            name=name, architecture=card.architecture, default=False,
            similarities=[s for s in SIMILARITIES if s != "mlp" or card.mlp is not None],
            sha256=card.sha256, metadata=card.metadata,
        ))
    return ModelList(models=models, default=default)
