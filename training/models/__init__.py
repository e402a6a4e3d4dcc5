"""Model registry, one file per architecture: ``create(name)`` and ``facts(name)`` for ``msaff``,
``unet32``, ``unet_attention``, ``mlp``.

Feature extractors take one grey channel (N, 1, H, W) and return F = 64 features at full
resolution, not normalised (the cosine is taken where features are compared). Each registers
its facts beside its definition (``ModelFacts``): the ``multiple`` its input height and width
must be (``pad_to_multiple``), its receptive field, and its learning-rate groups.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import nn


@dataclass(frozen=True)
class ModelFacts:
    """What the rest of the code needs to know about an architecture."""

    #: features: a feature extractor (N, 1, H, W) -> (N, 64, H, W); similarity: a decision head
    kind: Literal["features", "similarity"] = "features"
    #: trainable parameters of the paper's configuration (checked by the tests)
    parameters: int | None = None
    #: input height and width must be multiples of this (the service pads by reflection)
    multiple: int = 1
    #: receptive field, pixels (recorded in the card; the service's feature tiles overlap by it)
    receptive_field_px: int | None = None
    #: parameter-name prefixes of the decoder, bottleneck and encoder learning-rate groups
    #: (``training.loop.param_groups``); empty: one group
    lr_groups: Mapping[str, tuple[str, ...]] = field(default_factory=dict)


_REGISTRY: dict[str, Callable[[], nn.Module]] = {}
_FACTS: dict[str, ModelFacts] = {}


def register(name: str, facts: ModelFacts | None = None):
    """Register a factory under ``name`` with its facts."""

    def wrap(factory):
        _REGISTRY[name] = factory
        _FACTS[name] = facts or ModelFacts()
        return factory

    return wrap


def facts(name: str) -> ModelFacts:
    if name not in _FACTS:
        raise KeyError(f"unknown model {name!r}; known: {', '.join(available())}")
    return _FACTS[name]


def available(kind: str | None = None) -> list[str]:
    """Registered names, of one ``kind`` (features, similarity) when given."""
    return sorted(n for n in _REGISTRY if kind is None or _FACTS[n].kind == kind)


def create(name: str) -> nn.Module:
    """A freshly initialised model by name."""
    if name not in _REGISTRY:
        raise KeyError(f"unknown model {name!r}; known: {', '.join(available())}")
    return _REGISTRY[name]()


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def pad_to_multiple(x: torch.Tensor, multiple: int) -> tuple[torch.Tensor, tuple[int, int]]:
    """Pad (N, C, H, W) on the bottom and right by reflection to multiples of ``multiple``;
    returns the padded tensor and the original (H, W) to crop the output back."""
    h, w = x.shape[-2:]
    ph, pw = (-h) % multiple, (-w) % multiple
    if ph or pw:
        mode = "reflect" if ph < h and pw < w else "replicate"
        x = nn.functional.pad(x, (0, pw, 0, ph), mode=mode)
    return x, (h, w)


from training.models import mlp, msaff, unet32, unet_attention  # noqa: E402,F401  (registration)
