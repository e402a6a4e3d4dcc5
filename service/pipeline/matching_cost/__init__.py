"""Matching costs behind one interface, chosen by name: ``ncc`` or a model shipped in models/."""

from __future__ import annotations

from collections.abc import Callable

from service.pipeline.matching_cost.base import MatchingCost
from service.pipeline.matching_cost.ncc import ZeroMeanNCC

#: hand-crafted costs by name, each made from its window (pixels); learned ones come from models/
_REGISTRY: dict[str, Callable[..., MatchingCost]] = {"ncc": ZeroMeanNCC}


def create(
    name: str,
    window: int = 7,
    similarity: str = "cosine",
    threads: int | None = None,
    precision: str = "fp32",
    mlp_split: bool = False,
) -> MatchingCost:
    """A matching cost by name: ``ncc`` (with ``window``) or a shipped model of ``models/``
    (with ``similarity`` cosine, mlp or fused, feature graph ``precision`` fp32 or int8). Unknown names
    raise ``ModelError`` listing the known."""
    if name in _REGISTRY:
        return _REGISTRY[name](window=window)
    from service.inference import registry
    from service.pipeline.matching_cost.learned import LearnedCost

    if similarity == "fused":
        from service.pipeline.matching_cost.fusion.cost import FusedCost

        return FusedCost(registry.get(name), threads=threads, precision=precision)
    return LearnedCost(registry.get(name), similarity, threads=threads, precision=precision, mlp_split=mlp_split)


__all__ = ["MatchingCost", "ZeroMeanNCC", "create"]
