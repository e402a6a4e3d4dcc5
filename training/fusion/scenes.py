"""The fusion classifier's training scenes: Middlebury's training pairs (never cones), procedural
aerial scenes and warped photographs (plain, saturated, steep, noisy) from seeds of their own,
and pseudo-labelled real pairs."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from training.data.sample import StereoSample

#: seeds of the generated fusion scenes (the validation sets use 777/778, the held-out aerial
#: evaluation 12345, the synthetic aerial test 2024)
SEED_AERIAL, SEED_WARPED, SEED_CHECK = 4101, 4102, 4103
#: seeds of the saturated scenes (``saturated_scenes``: aerial, warped, tone curves); 4104 is the
#: warped check scenes'
SEED_SATURATED = 4105
#: seed of the steep scenes (``steep_scenes``: floors and slanted layers); 4106 is the saturated
#: scenes' tone curves
SEED_STEEP = 4107
#: seed of the noisy scenes (``noisy_scenes``: warped photographs with sensor noise)
SEED_NOISY = 4108
#: the noisy scenes' Gaussian noise in both views (grey levels of 255, drawn per scene)
NOISY_LEVELS = (2.0, 5.0)
#: the steep scenes' floors rise this fast towards the image bottom (px of disparity per row)
#: and their layers slant up to ``STEEP_SLANT`` px per px
STEEP_FLOOR = (0.3, 1.0)
STEEP_SLANT = 0.5
MIDDLEBURY_TRAINING = ("tsukuba", "venus", "teddy")


def check_middlebury_scenes(names: Sequence[str]) -> tuple[str, ...]:
    """The Middlebury scenes a classifier may train on: a subset of ``MIDDLEBURY_TRAINING``
    (cones is held out of all training); ValueError otherwise."""
    names = tuple(names)
    if "cones" in names:
        raise ValueError("cones is held out of all training, tuning and calibration")
    unknown = [n for n in names if n not in MIDDLEBURY_TRAINING]
    if unknown or len(set(names)) != len(names):
        raise ValueError(
            f"Middlebury scenes must be distinct names among {', '.join(MIDDLEBURY_TRAINING)}, not {', '.join(names)}"
        )
    return names


def generated_scenes(
    count: int, seed_aerial: int = SEED_AERIAL, seed_warped: int = SEED_WARPED, size: tuple[int, int] = (256, 384)
) -> list[StereoSample]:
    """``count`` generated scenes, half procedural aerial and half warped photographs."""
    from training.data.procedural import AerialSceneConfig, aerial_scene
    from training.data.warping import warped_scene

    ra, rw = np.random.default_rng(seed_aerial), np.random.default_rng(seed_warped)
    half = count // 2
    return [aerial_scene(ra, AerialSceneConfig(size=size)) for _ in range(half)] + [
        warped_scene(rw, size) for _ in range(count - half)
    ]


def saturated_scenes(count: int, size: tuple[int, int] = (256, 384)) -> list[StereoSample]:
    """``count`` generated scenes (other seeds than ``generated_scenes``) with clipped shadows
    and highlights (``training.data.augment.saturate``): flat regions, where neither NCC nor the
    features can tell candidates apart, which the classifier must learn to leave to SGM."""
    from training.data.augment import saturate

    rng = np.random.default_rng(SEED_SATURATED + 2)
    return [saturate(s, rng) for s in generated_scenes(count, SEED_SATURATED, SEED_SATURATED + 1, size)]


def steep_scenes(count: int, size: tuple[int, int] = (256, 384)) -> list[StereoSample]:
    """``count`` warped photographs with a floor below a random horizon (disparity rising by
    0.3 to 1 px a row towards the bottom, as a floor or a road seen from eye height) and layers
    slanted up to 0.5 px per px: the generated scenes slant 0.1 at most, the real pairs' floors
    and roofs far more, and on such slants a 3 x 3 window and the features' 170 px field each
    see rows of other disparities."""
    from training.data.warping import warped_scene

    rng = np.random.default_rng(SEED_STEEP)
    return [warped_scene(rng, size, slant=STEEP_SLANT, floor=STEEP_FLOOR) for _ in range(count)]


def noisy_scenes(count: int, size: tuple[int, int] = (256, 384)) -> list[StereoSample]:
    """``count`` warped photographs with Gaussian noise of ``NOISY_LEVELS`` grey levels in both
    views, drawn independently: pairs whose noise drowns part of the texture, where the fused
    cost's aggregated inputs smooth more (``FusionSpec.noise_adaptive``)."""
    from training.data.warping import warped_scene

    rng = np.random.default_rng(SEED_NOISY)
    out = []
    for _ in range(count):
        s = warped_scene(rng, size)
        level = rng.uniform(*NOISY_LEVELS) / 255.0
        noisy = [np.clip(v + rng.normal(0.0, level, v.shape), 0.0, 1.0).astype(np.float32) for v in (s.left, s.right)]
        out.append(dataclasses.replace(s, left=noisy[0], right=noisy[1]))
    return out


def pseudo_pairs(paths: Sequence[str | Path]) -> list[StereoSample]:
    """The pseudo-labelled pairs of ``paths`` (``.npz`` files, or folders whose ``*.npz`` are
    read in name order); a path that holds none, or a pair without a single label, is refused."""
    from training.data import pseudo

    files: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(q for q in p.glob("*.npz") if not q.name.endswith(".tmp.npz"))
            if not found:
                raise ValueError(f"no pseudo-labelled pair (.npz) in {p}")
            files += found
        elif p.is_file():
            files.append(p)
        else:
            raise ValueError(f"no pseudo-labelled pair at {p}")
    pairs = [pseudo.load(f) for f in files]
    for f, s in zip(files, pairs):
        if not np.isfinite(s.disparity).any():
            raise ValueError(f"{f} has no labelled pixel")
    return pairs
