"""Collected samples on disk (``--cache``), with the recipe they were drawn with: a cache is read
back only for the same recipe."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import TypedDict

import numpy as np

from service.inference import registry
from service.pipeline.matching_cost.fusion.spec import FusionSpec
from training.data.sample import StereoSample
from training.fusion.scenes import MIDDLEBURY_TRAINING


class Sampling(TypedDict):
    """The arguments ``collect`` and ``sample_recipe`` share (``fit`` passes one set to both)."""

    spec: FusionSpec
    middlebury_root: str | None
    scenes: int
    pixels: int
    middlebury_pixels: int | None
    extra: Sequence[StereoSample]
    extra_pixels: int | None
    saturated: int
    middlebury_scenes: Sequence[str]
    steep: int
    noisy: int


def sample_recipe(
    card: registry.ModelCard,
    spec: FusionSpec,
    middlebury_root: str | None,
    scenes: int,
    pixels: int,
    middlebury_pixels: int | None = None,
    extra: Sequence[StereoSample] = (),
    extra_pixels: int | None = None,
    saturated: int = 0,
    middlebury_scenes: Sequence[str] = MIDDLEBURY_TRAINING,
    steep: int = 0,
    weak: Sequence[registry.ModelCard] = (),
    noisy: int = 0,
) -> dict:
    """What a collection of samples depends on (``collect``'s arguments and the SHA-256 of the
    feature graph and of the ``weak`` ones), as recorded in a ``--cache`` file. The sampling
    seed is not part of it: a cache drawn with another seed is another draw of the same recipe.
    ``steep`` and ``noisy`` are recorded only when used, so that caches drawn before they existed
    still match."""
    recipe = {
        "features_sha256": card.features_sha256,
        "inputs": spec.as_card(),
        "middlebury_scenes": list(middlebury_scenes) if middlebury_root else [],
        "scenes": scenes,
        "saturated": saturated,
        "pixels": pixels,
        "middlebury_pixels": middlebury_pixels if middlebury_pixels is not None else pixels,
        "extra": [s.source for s in extra],
        "extra_pixels": (extra_pixels if extra_pixels is not None else pixels) if extra else None,
        "weak_features_sha256": [w.features_sha256 for w in weak],
    }
    if steep:
        recipe["steep"] = steep
    if noisy:
        recipe["noisy"] = noisy
    return recipe


def write_cache(path: str | Path, x: np.ndarray, y: np.ndarray, names: Sequence[str], recipe: dict, seed: int) -> None:
    """Collected samples and the recipe (``sample_recipe``) and seed they were drawn with."""
    np.savez(path, x=x, y=y, names=np.array(names), recipe=np.array(json.dumps(recipe, sort_keys=True)), seed=seed)


def read_cache(path: str | Path, recipe: dict) -> tuple[np.ndarray, np.ndarray, list[str], int]:
    """(inputs, targets, names, sampling seed) of a cache written by ``write_cache``; ValueError,
    naming what differs, when it was collected with another recipe or records none."""
    with np.load(path, allow_pickle=False) as z:
        if "recipe" not in z:
            raise ValueError(f"{path} records no sampling recipe (an older cache); delete it or name another")
        cached = json.loads(str(z["recipe"]))
        asked = json.loads(json.dumps(recipe, sort_keys=True))
        differ = sorted(k for k in set(cached) | set(asked) if cached.get(k) != asked.get(k))
        if differ:
            detail = "; ".join(f"{k}: cached {cached.get(k)!r}, asked {asked.get(k)!r}" for k in differ)
            raise ValueError(f"{path} was collected with another recipe ({detail}); delete it or name another")
        return z["x"], z["y"], [str(v) for v in z["names"]], int(z["seed"])
