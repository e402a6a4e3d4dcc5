"""Classifier samples of a scene: its inputs in the banded volumes the matcher would build (the
fused cost's own ``inputs``), and soft targets from the true disparity."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from service.inference import registry
from service.pipeline import pyramid
from service.pipeline.intervals import dilate
from service.pipeline.matching_cost.fusion.cost import FusedCost
from service.pipeline.matching_cost.fusion.spec import AGGREGATION_PENALTIES, FusionSpec
from service.pipeline.sgm import Penalties
from training.data.sample import StereoSample
from training.fusion.scenes import (
    MIDDLEBURY_TRAINING,
    SEED_AERIAL,
    SEED_NOISY,
    SEED_SATURATED,
    SEED_STEEP,
    SEED_WARPED,
    check_middlebury_scenes,
    generated_scenes,
    noisy_scenes,
    saturated_scenes,
    steep_scenes,
)

#: pixels this close (px) to a depth jump make half of each scene's samples
JUMP_BAND = 12.0


def _level_truth(disp: np.ndarray, occluded: np.ndarray, level: int) -> tuple[np.ndarray, np.ndarray]:
    """True disparity (level pixels, NaN unknown or mixed) and occlusion at pyramid ``level``."""
    for _ in range(level):
        h, w = disp.shape
        d = np.pad(disp, ((0, h % 2), (0, w % 2)), mode="edge")
        o = np.pad(occluded, ((0, h % 2), (0, w % 2)), mode="edge")
        blocks = np.stack([d[0::2, 0::2], d[1::2, 0::2], d[0::2, 1::2], d[1::2, 1::2]])
        # a block with an unknown or mixed (depth jump) truth is unknown at the coarse level
        spread = blocks.max(axis=0) - blocks.min(axis=0)
        disp = np.where(spread <= 1.0, blocks.mean(axis=0) / 2, np.nan).astype(np.float32)
        occluded = o[0::2, 0::2] | o[1::2, 0::2] | o[0::2, 1::2] | o[1::2, 1::2]
    return disp, occluded


def distance_to_jumps(truth: np.ndarray, step: float = 1.5) -> np.ndarray:
    """Distance (px) of each pixel to the nearest depth jump: a step of more than ``step`` px of
    disparity between adjacent pixels (unknown truth counts as no jump)."""
    from scipy.ndimage import distance_transform_edt

    t = np.nan_to_num(truth, nan=0.0)
    known = np.isfinite(truth)
    jump = np.zeros(truth.shape, bool)
    dx = (np.abs(np.diff(t, axis=1)) > step) & known[:, 1:] & known[:, :-1]
    dy = (np.abs(np.diff(t, axis=0)) > step) & known[1:] & known[:-1]
    jump[:, 1:] |= dx
    jump[:, :-1] |= dx
    jump[1:] |= dy
    jump[:-1] |= dy
    if not jump.any():
        return np.full(truth.shape, np.inf)
    return distance_transform_edt(~jump)


def level_bands(
    truth: np.ndarray, dmin: int, dmax: int, rng: np.random.Generator, full: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Intervals as the matcher builds them: the whole range, or the coarse disparity (the truth
    with a random error) dilated by 7 in disparity over 7 x 7 (``intervals.dilate``)."""
    shape = truth.shape
    if full:
        return np.full(shape, dmin, np.int32), np.full(shape, dmax, np.int32)
    filled = np.where(np.isfinite(truth), truth, np.nanmedian(truth))
    coarse = np.rint(filled + rng.normal(0.0, 0.7, shape)).astype(np.float32)
    lo, hi = dilate(coarse, dmin, dmax, dilate_disp=7, dilate_plane=3)  # the matcher's dilation
    return lo.astype(np.int32), hi.astype(np.int32)


def level_inputs(cost: FusedCost, img_l, img_r, ok_l, ok_r, lo, hi):
    """(inputs (N, F), mask (H, W, K) of the cells given to the classifier) of a whole level, as the
    matcher computes them."""
    cost.prepare(img_l, img_r, ok_l, ok_r)
    xs, masks = [], []
    for _, _, x, _, kept in cost.inputs(slice(0, img_l.shape[0]), lo, hi):
        xs.append(x.T)
        masks.append(kept)
    return np.concatenate(xs), np.concatenate(masks)


def scene_samples(
    sample: StereoSample,
    card: registry.ModelCard,
    rng: np.random.Generator,
    spec: FusionSpec,
    pixels: int = 20000,
    levels: tuple[int, ...] = (0, 1),
    threads: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(inputs (N, F), targets (N,)) of ``pixels`` random pixels' candidate cells per level."""
    xs, ys = [], []
    known = np.isfinite(sample.disparity)
    dmin = int(np.floor(np.nanmin(sample.disparity))) - 2
    dmax = int(np.ceil(np.nanmax(sample.disparity))) + 2
    ones = np.ones(sample.shape, bool)
    pyr_l = pyramid.build(sample.left, ones, max(levels))
    pyr_r = pyramid.build(sample.right, ones, max(levels))
    for level in levels:
        (img_l, ok_l), (img_r, ok_r) = pyr_l[level], pyr_r[level]
        truth, occ = _level_truth(np.where(known, sample.disparity, np.nan), sample.occluded, level)
        lmin, lmax = int(np.floor(dmin / 2**level)), int(np.ceil(dmax / 2**level))
        lo, hi = level_bands(truth, lmin, lmax, rng, full=level > 0 and rng.random() < 0.5)
        cost = FusedCost(card, threads, spec=spec, classifier=False)
        x, valid = level_inputs(cost, img_l, img_r, ok_l, ok_r, lo, hi)
        # per-cell targets in the same (C) order as the inputs
        d = lo[:, :, None] + np.arange(valid.shape[2], dtype=np.int32)
        err = np.abs(d - truth[:, :, None])
        target = np.where(occ[:, :, None], 0.0, np.clip(1.0 - err, 0.0, 1.0))
        usable = (np.isfinite(truth) | occ)[:, :, None] & valid
        usable &= np.isfinite(target)
        # half the pixels from within JUMP_BAND px of a depth jump, where a wide receptive field
        # fattens the foreground and SGM cannot repair it
        pick = np.zeros(valid.shape[:2], bool)
        has = usable.any(axis=2)
        near = has & (distance_to_jumps(truth) < JUMP_BAND)
        for region, share in ((near, 0.5), (has & ~near, 0.5)):
            flat = np.flatnonzero(region)
            pick.flat[rng.choice(flat, size=min(int(pixels * share), flat.size), replace=False)] = True
        keep = (usable & pick[:, :, None])[valid]
        xs.append(x[keep])
        ys.append(target[valid][keep].astype(np.float32))
    return np.concatenate(xs), np.concatenate(ys)


def aggregation_penalties(scale: float = 1.0) -> dict:
    """The aggregated inputs' SGM penalties (``AGGREGATION_PENALTIES``) with P1 and the adaptive
    P2 (its alpha and gamma) times ``scale``: its edge shape kept."""
    scaled = Penalties(**AGGREGATION_PENALTIES).scaled(scale)
    return {key: getattr(scaled, key) for key in AGGREGATION_PENALTIES}  # the card's keys, as shipped


def collect(
    card: registry.ModelCard,
    middlebury_root: str | None,
    scenes: int,
    rng: np.random.Generator,
    spec: FusionSpec,
    pixels: int = 20000,
    middlebury_pixels: int | None = None,
    extra: Sequence[StereoSample] = (),
    extra_pixels: int | None = None,
    saturated: int = 0,
    middlebury_scenes: Sequence[str] = MIDDLEBURY_TRAINING,
    steep: int = 0,
    noisy: int = 0,
    log=print,
) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Classifier samples of the Middlebury training scenes, ``scenes`` generated ones and
    ``extra`` (pseudo-labelled pairs, NaN where unlabelled; ``extra_pixels`` each, default
    ``pixels``), with their names; ``saturated`` more generated scenes with clipped tones
    (``saturated_scenes``, ``pixels`` each); ``steep`` more with floors and steep slants
    (``steep_scenes``, ``pixels`` each); ``noisy`` more with sensor noise (``noisy_scenes``,
    ``pixels`` each); ``middlebury_scenes`` (default all three) leaves
    a training scene out, so that it measures the classifier on a real pair it never saw."""
    samples: list[StereoSample] = []
    names: list[str] = []
    if middlebury_root:
        from training.data.middlebury import load

        for name in check_middlebury_scenes(middlebury_scenes):
            samples.append(load(middlebury_root, name))
            names.append(f"middlebury/{name}")
    samples += generated_scenes(scenes)
    names += [
        f"generated aerial seed {SEED_AERIAL} x {scenes // 2}",
        f"generated warped seed {SEED_WARPED} x {scenes - scenes // 2}",
    ]
    if saturated:
        samples += saturated_scenes(saturated)
        names += [
            f"generated saturated aerial seed {SEED_SATURATED} x {saturated // 2}",
            f"generated saturated warped seed {SEED_SATURATED + 1} x {saturated - saturated // 2}",
        ]
    if steep:
        samples += steep_scenes(steep)
        names.append(f"generated steep warped seed {SEED_STEEP} x {steep}")
    if noisy:
        samples += noisy_scenes(noisy)
        names.append(f"generated noisy warped seed {SEED_NOISY} x {noisy}")
    samples += list(extra)
    names += [s.source for s in extra]
    xs, ys = [], []
    real = middlebury_pixels if middlebury_pixels is not None else pixels
    labelled = extra_pixels if extra_pixels is not None else pixels
    for i, s in enumerate(samples):
        if s.source.startswith("middlebury/"):
            n = real
        elif s.source.startswith("pseudo/"):
            n = labelled
        else:
            n = pixels
        x, y = scene_samples(s, card, rng, spec, n)
        xs.append(x)
        ys.append(y)
        log(f"scene {i + 1}/{len(samples)} {s.source or 'generated'}: {x.shape[0]} cells")
    return np.concatenate(xs), np.concatenate(ys), names
