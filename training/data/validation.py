"""The generated validation set: 6 procedural aerial scenes (seed 777) and 6 warped photographs
(seed 778), 256 x 320 px, which no training run draws (training seeds are small integers and
scenes are drawn from each run's own generator)."""

from __future__ import annotations

import numpy as np

from training.data.procedural import AerialSceneConfig, aerial_scene
from training.data.sample import StereoSample
from training.data.warping import warped_scene

DESCRIPTION = "generated validation set (6 aerial seed 777, 6 warped photographs seed 778, 256 x 320 px)"


def validation_set(count: int = 6) -> list[StereoSample]:
    """``count`` aerial scenes then ``count`` warped photographs, the same on every call."""
    rng_a, rng_w = np.random.default_rng(777), np.random.default_rng(778)
    return [aerial_scene(rng_a, AerialSceneConfig(size=(256, 320))) for _ in range(count)] + [
        warped_scene(rng_w, (256, 320)) for _ in range(count)
    ]
