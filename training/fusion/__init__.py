"""Train a cost-fusion classifier (``similarity fused``): a fusion model of its own, or a feature model's.

Samples: for each training scene and pyramid level 0 and 1, the classifier's inputs (``FusionSpec``:
NCC and census at their windows, Birchfield-Tomasi, their SGM aggregations, and the model's cosine
where the spec reads it) in banded volumes like the matcher's: intervals made from the true
disparity with a random error, dilated by 7 in disparity over 7 x 7 (``samples.level_bands``,
near the matcher's ``intervals.propagate`` but not it), or the whole range as at the pyramid's
top. The inputs come from ``FusedCost.inputs`` on those volumes: exactly what the matcher feeds
the classifier. Target per cell: max(0, 1 - |d - D|) at non-occluded
pixels (soft, so the cost keeps a sub-pixel shape), 0 at every cell of an occluded pixel.

Scenes: tsukuba, venus and teddy (never cones), procedural aerial scenes and warped photographs
from seeds that no validation or evaluation set uses. Run ``python -m training fuse`` (the shipped
classifier's full command is its card's ``fusion.command``; ``--steps N`` instead of ``--minutes``
gives the same classifier on every machine).

The package: ``scenes`` (what it trains on), ``samples`` (the cells and their targets),
``cache`` (samples on disk, by recipe), ``classifier`` (train, export, check), ``recipe`` (the
validated recipe of a run, written to its card) and ``fit`` (the whole run and its card).
"""

from training.fusion.cache import read_cache, sample_recipe, write_cache
from training.fusion.classifier import SCHEDULES, evaluate_wta, export_classifier, train_classifier
from training.fusion.fit import DEFAULT_FUSION_NAME, fit, fuse, weak_cards
from training.fusion.recipe import FuseRecipe
from training.fusion.samples import aggregation_penalties, collect, distance_to_jumps, scene_samples
from training.fusion.scenes import (
    MIDDLEBURY_TRAINING,
    NOISY_LEVELS,
    check_middlebury_scenes,
    generated_scenes,
    noisy_scenes,
    pseudo_pairs,
    saturated_scenes,
    steep_scenes,
)

__all__ = [
    "DEFAULT_FUSION_NAME",
    "FuseRecipe",
    "MIDDLEBURY_TRAINING",
    "NOISY_LEVELS",
    "SCHEDULES",
    "aggregation_penalties",
    "check_middlebury_scenes",
    "collect",
    "distance_to_jumps",
    "evaluate_wta",
    "export_classifier",
    "fit",
    "fuse",
    "generated_scenes",
    "noisy_scenes",
    "pseudo_pairs",
    "read_cache",
    "sample_recipe",
    "saturated_scenes",
    "scene_samples",
    "steep_scenes",
    "train_classifier",
    "weak_cards",
    "write_cache",
]
