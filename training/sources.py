"""Training data sources from a config: generated scenes (kept in a slowly refreshed pool, since
a scene feeds many tiles), Middlebury pairs and user folders."""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

import numpy as np

from training.data import folder as folder_data
from training.data import middlebury as middlebury_data
from training.data import pseudo
from training.data.procedural import AerialSceneConfig, aerial_scene
from training.data.sample import StereoSample
from training.data.warping import warped_scene

Source = Callable[[np.random.Generator], StereoSample]


class ScenePool:
    """Draws from a pool of generated scenes, regenerating one with probability ``refresh``."""

    def __init__(self, make: Source, size: int, refresh: float, rng: np.random.Generator) -> None:
        self.make, self.refresh = make, refresh
        self.pool = [make(rng) for _ in range(size)]

    def __call__(self, rng: np.random.Generator) -> StereoSample:
        if rng.random() < self.refresh:
            self.pool[int(rng.integers(len(self.pool)))] = self.make(rng)
        return self.pool[int(rng.integers(len(self.pool)))]


def _choice(samples: list[StereoSample]) -> Source:
    """A source drawing one of ``samples`` uniformly."""

    def draw(rng: np.random.Generator) -> StereoSample:
        return samples[int(rng.integers(len(samples)))]

    return draw


def build_sources(
    data: dict, rng: np.random.Generator, tile: tuple[int, int], margin: int = 64, rows: int = 0
) -> list[tuple[float, Source]]:
    """[(weight, source)] from the ``[data]`` table of a training config; generated scenes are
    large enough to hold a whole crop (the tile, ``margin`` columns and ``rows`` rows on each
    side) with room to move."""
    size = (max(tile[0] + 2 * rows + 32, 160), max(tile[1] + 2 * margin + 64, 256))
    out: list[tuple[float, Source]] = []
    pool, refresh = int(data.get("pool", 12)), float(data.get("refresh", 0.25))
    if data.get("aerial", 0) > 0:
        cfg = AerialSceneConfig(size=size)
        out.append((float(data["aerial"]), ScenePool(lambda r: aerial_scene(r, cfg), pool, refresh, rng)))
    if data.get("warped", 0) > 0:
        out.append((float(data["warped"]), ScenePool(partial(warped_scene, size=size), pool, refresh, rng)))
    if data.get("middlebury", 0) > 0:
        scenes = [middlebury_data.load(data["middlebury_root"], n) for n in data.get("middlebury_scenes", [])]
        if scenes:
            out.append((float(data["middlebury"]), _choice(scenes)))
    if data.get("folder"):
        samples = [folder_data.load(p) for p in folder_data.pairs(data["folder"])]
        if samples:
            out.append((float(data.get("folder_weight", 1.0)), _choice(samples)))
    if data.get("labels"):  # pseudo-labelled pairs (training.adaptation): a list of .npz files
        labelled = [pseudo.load(p) for p in data["labels"]]
        out.append((float(data.get("labels_weight", 1.0)), _choice(labelled)))
    if not out:
        raise ValueError("the [data] table selects no source")
    return out
