"""Matching costs behind one interface, chosen by name (``ncc`` now; learned costs plug in here)."""

from __future__ import annotations

from service.pipeline.matching_cost.base import MatchingCost
from service.pipeline.matching_cost.ncc import ZeroMeanNCC

_REGISTRY: dict[str, type[MatchingCost]] = {"ncc": ZeroMeanNCC}


def available() -> list[str]:
    """Names of the registered matching costs."""
    return sorted(_REGISTRY)


def create(name: str, **kwargs) -> MatchingCost:
    """A matching cost by name; unknown names raise ``KeyError`` listing the known ones."""
    try:
        cls = _REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown matching cost {name!r}; known: {', '.join(available())}") from None
    return cls(**kwargs)


__all__ = ["MatchingCost", "ZeroMeanNCC", "available", "create"]
