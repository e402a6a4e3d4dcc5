"""Model registry: ``create(name)`` for ``msaff``, ``unet32``, ``unet_attention``, ``mlp``.

Feature extractors take one grey channel (N, 1, H, W) and return F = 64 features at full
resolution, not normalised (the cosine is taken where features are compared). Each declares
``multiple``: the input height and width must be multiples of it (``pad_to_multiple``).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

_REGISTRY: dict[str, Callable[[], nn.Module]] = {}


def register(name: str):
    def wrap(factory):
        _REGISTRY[name] = factory
        return factory

    return wrap


def available() -> list[str]:
    return sorted(_REGISTRY)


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
