"""Train a cost-fusion classifier (``similarity fused``): a fusion model of its own, or a feature model's.

Samples: for each training scene and pyramid level 0 and 1, the classifier's inputs (``FusionSpec``:
NCC, SGM-aggregated NCC, the model's cosine) in the banded volumes the matcher would build: intervals
propagated from the true disparity as the matcher propagates its coarse one ([min - 7, max + 7]
over 7 x 7, with a random error of the coarse level), or the whole range as at the pyramid's top.
The inputs come from ``FusedCost.inputs`` (``fusion_inputs``) on those volumes: exactly what the
matcher feeds the classifier. Target per cell: max(0, 1 - |d - D|) at non-occluded
pixels (soft, so the cost keeps a sub-pixel shape), 0 at every cell of an occluded pixel.

Scenes: tsukuba, venus and teddy (never cones), procedural aerial scenes and warped photographs
from seeds that no validation or evaluation set uses. Run:
``python -m training fuse --model msaff [--scenes 24] [--minutes 3] [--hidden 16]``.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TypedDict

import numpy as np
from scipy.ndimage import maximum_filter, minimum_filter

from service.inference import card as card_schema
from service.inference import registry
from service.pipeline import pyramid
from service.pipeline.matching_cost.fusion.cost import FusedCost
from service.pipeline.matching_cost.fusion.inputs import RANGE_WINDOW
from service.pipeline.matching_cost.fusion.spec import AGGREGATION_PENALTIES, FUSION_WINDOWS, FusionSpec
from service.pipeline.noise import ramp
from service.pipeline.sgm import Penalties
from training.data.sample import StereoSample

#: the fusion model a classifier that reads no cosine is written as (``fit``'s ``fusion_name``)
DEFAULT_FUSION_NAME = "fusion"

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
#: learning-rate schedules of ``train_classifier``
SCHEDULES = ("step", "cosine")
#: pixels this close (px) to a depth jump make half of each scene's samples
JUMP_BAND = 12.0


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


def check_schedule(schedule: str) -> str:
    """``schedule`` if it is one of ``SCHEDULES``; ValueError otherwise."""
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule must be {' or '.join(SCHEDULES)}, not {schedule!r}")
    return schedule


def check_members(members: int) -> int:
    """``members`` if it is 1 or more; ValueError otherwise."""
    if members < 1:
        raise ValueError(f"members must be 1 or more, not {members}")
    return members


def check_steps(steps: int | None) -> int | None:
    """``steps`` if it is None (a time budget) or positive; ValueError otherwise."""
    if steps is not None and steps < 1:
        raise ValueError(f"steps must be positive, not {steps}")
    return steps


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


def _bands(
    truth: np.ndarray, dmin: int, dmax: int, rng: np.random.Generator, full: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Intervals as the matcher builds them: the whole range, or the coarse disparity (the truth
    with a random error) dilated by 7 in disparity over 7 x 7."""
    shape = truth.shape
    if full:
        return np.full(shape, dmin, np.int32), np.full(shape, dmax, np.int32)
    filled = np.where(np.isfinite(truth), truth, np.nanmedian(truth))
    coarse = np.rint(filled + rng.normal(0.0, 0.7, shape)).astype(np.int32)
    lo = np.clip(minimum_filter(coarse, 7) - 7, dmin, dmax)
    hi = np.clip(maximum_filter(coarse, 7) + 7, dmin, dmax)
    return lo.astype(np.int32), hi.astype(np.int32)


def _level_volumes(cost: FusedCost, img_l, img_r, ok_l, ok_r, lo, hi):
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
        lo, hi = _bands(truth, lmin, lmax, rng, full=level > 0 and rng.random() < 0.5)
        cost = FusedCost(card, threads, spec=spec, classifier=False)
        x, valid = _level_volumes(cost, img_l, img_r, ok_l, ok_r, lo, hi)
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


class _Sampling(TypedDict):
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


def weak_cards(card: registry.ModelCard, folders: Sequence[str | Path]) -> list[registry.ModelCard]:
    """The cards of ``card``'s model in ``folders`` (other feature graphs of its architecture);
    ValueError when one has none, another architecture or the same graph."""
    cards = []
    for folder in folders:
        try:
            weak = registry.get(card.name, Path(folder))
        except Exception as exc:
            raise ValueError(f"weak features {folder}: {exc}") from exc
        if weak.architecture != card.architecture:
            raise ValueError(f"weak features {folder}: architecture {weak.architecture}, not {card.architecture}")
        if weak.features_sha256 == card.features_sha256:
            raise ValueError(f"weak features {folder}: the same feature graph as the model's")
        cards.append(weak)
    return cards


def train_classifier(
    x: np.ndarray,
    y: np.ndarray,
    hidden: int = 32,
    minutes: float = 4.0,
    seed: int = 0,
    schedule: str = "step",
    log=print,
    steps: int | None = None,
    members: int = 1,
):
    """A two-hidden-layer MLP (ReLU) trained with BCE on soft targets, inputs standardised
    inside the model. Returns the torch module (eval mode).

    The budget is ``minutes`` of wall time, or with ``steps`` that many optimiser steps (the
    same classifier whatever the machine's speed), per member. ``schedule``: ``step`` (Adam at
    3e-3 for one epoch, then 1e-3 until the budget is spent: the final iterate keeps Adam's
    noise) or ``cosine`` (3e-3 decayed to 0 over the budget, by elapsed time or steps, so the run
    ends on a settled iterate). ``members`` > 1 trains that many MLPs on the same cells (seeds
    ``seed``, ``seed + 1``, ...: their initialisation and batch order differ) and returns their
    average as one MLP of ``members * hidden`` units a layer (the first layers stacked, the second
    block-diagonal, the output weights divided by ``members``): its logit is exactly the mean of
    the members' logits."""
    check_schedule(schedule)
    check_steps(steps)
    check_members(members)
    import torch

    f = x.shape[1]
    mean = torch.tensor(x.mean(axis=0))
    std = torch.tensor(x.std(axis=0) + 1e-4)

    class Fusion(torch.nn.Module):
        """Reads (F, N), one input per row (the layout ``fusion_inputs`` writes), so that the
        graph runs column-major matrix products without a transpose."""

        def __init__(self, width: int) -> None:
            super().__init__()
            self.register_buffer("mean", mean[:, None])
            self.register_buffer("std", std[:, None])
            self.l1 = torch.nn.Linear(f, width)
            self.l2 = torch.nn.Linear(width, width)
            self.l3 = torch.nn.Linear(width, 1)
            #: optimiser steps taken (recorded in the card; summed over the members)
            self.steps = 0

        def forward(self, inputs):
            z = (inputs - self.mean) / self.std
            z = torch.relu(self.l1.weight @ z + self.l1.bias[:, None])
            z = torch.relu(self.l2.weight @ z + self.l2.bias[:, None])
            return (self.l3.weight @ z + self.l3.bias[:, None])[0]

    xt, yt = torch.from_numpy(x), torch.from_numpy(y)
    loss_fn = torch.nn.BCEWithLogitsLoss()
    batch = min(16384, xt.shape[0])

    def train_one(member_seed: int, tag: str) -> Fusion:
        torch.manual_seed(member_seed)
        model = Fusion(hidden)
        opt = torch.optim.Adam(model.parameters(), lr=3e-3)
        t0 = time.perf_counter()
        step = 0
        deadline = t0 + 60 * minutes

        def spent() -> float:
            """The share of the budget spent."""
            if steps is not None:
                return step / steps
            return (time.perf_counter() - t0) / (deadline - t0)

        total_steps = None
        while spent() < 1.0:
            perm = torch.randperm(xt.shape[0])
            for s in range(0, xt.shape[0] - batch + 1, batch):
                if schedule == "cosine":
                    done = min(1.0, spent())
                    for g in opt.param_groups:
                        g["lr"] = 3e-3 * 0.5 * (1.0 + np.cos(np.pi * done))
                idx = perm[s : s + batch]
                loss = loss_fn(model(xt[idx].T), yt[idx])
                opt.zero_grad()
                loss.backward()
                opt.step()
                step += 1
                if step % 500 == 0:
                    log(f"{tag}step {step} loss {loss.item():.4f} ({time.perf_counter() - t0:.0f} s)")
                if spent() >= 1.0:
                    break
            if total_steps is None and schedule == "step":  # after the first epoch, a lower rate
                total_steps = step
                for g in opt.param_groups:
                    g["lr"] = 1e-3
        model.eval()
        model.steps = step
        return model

    if members == 1:
        return train_one(seed, "")
    trained = [train_one(seed + k, f"member {k + 1}/{members}: ") for k in range(members)]
    merged = Fusion(members * hidden)
    with torch.no_grad():
        merged.l1.weight.copy_(torch.cat([m.l1.weight for m in trained]))
        merged.l1.bias.copy_(torch.cat([m.l1.bias for m in trained]))
        merged.l2.weight.copy_(torch.block_diag(*[m.l2.weight for m in trained]))
        merged.l2.bias.copy_(torch.cat([m.l2.bias for m in trained]))
        merged.l3.weight.copy_(torch.cat([m.l3.weight for m in trained], dim=1) / members)
        merged.l3.bias.copy_(torch.stack([m.l3.bias for m in trained]).mean(dim=0))
    merged.eval()
    merged.steps = sum(m.steps for m in trained)
    return merged


def export_classifier(model, path: Path, inputs: int) -> None:
    import torch

    dummy = torch.zeros(inputs, 4)
    torch.onnx.export(
        model,
        (dummy,),
        str(path),
        input_names=["inputs"],
        output_names=["logits"],
        dynamic_axes={"inputs": {1: "cells"}, "logits": {0: "cells"}},
        opset_version=17,
        dynamo=False,
    )


def evaluate_wta(
    card: registry.ModelCard, model, spec: FusionSpec, scenes: list[StereoSample], rng: np.random.Generator
) -> dict:
    """Winner-take-all bad-1 (% of non-occluded known pixels) of the fusion on ``scenes`` at
    level 0 with propagated bands, and of the best single input (the per-pixel value of fusing)."""
    import torch

    bad = np.zeros(spec.costs + 1)
    total = 0
    for s in scenes:
        truth = s.disparity
        dmin = int(np.floor(np.nanmin(truth))) - 2
        dmax = int(np.ceil(np.nanmax(truth))) + 2
        lo, hi = _bands(truth, dmin, dmax, rng, full=False)
        ones = np.ones(s.shape, bool)
        cost = FusedCost(card, spec=spec, classifier=False)
        x, valid = _level_volumes(cost, s.left, s.right, ones, ones, lo, hi)
        with torch.no_grad():
            logit = model(torch.from_numpy(np.ascontiguousarray(x.T))).numpy()
        ok = np.isfinite(truth) & ~s.occluded
        volumes = []
        for j in range(spec.costs):
            v = np.full(valid.shape, np.inf, np.float32)
            v[valid] = x[:, 3 * j]
            volumes.append(v)
        fused = np.full(valid.shape, np.inf, np.float32)
        fused[valid] = -logit
        for j, v in enumerate([*volumes, fused]):
            d = lo + np.argmin(v, axis=2)
            bad[j] += float((np.abs(d - truth) > 1)[ok].sum())
        total += int(ok.sum())
    names = card_schema.fusion_experts(spec.as_card()) + ["fused"]
    return {n: round(100 * float(b) / max(1, total), 2) for n, b in zip(names, bad)}


def fuse(
    model_name: str,
    middlebury_root: str | None,
    scenes: int = 24,
    minutes: float = 3.0,
    hidden: int = 16,
    pixels: int = 20000,
    seed: int = 0,
    aggregated: tuple[int, ...] = (0,),
    census: tuple[int, ...] = (),
    bt: bool = False,
    windows: tuple[int, ...] = FUSION_WINDOWS,
    cache: str | None = None,
    directions: int = 8,
    prune: float = 0.2,
    aggregate_cosine: bool = False,
    check_scenes: int = 4,
    middlebury_pixels: int | None = None,
    sgm_directions: int = 4,
    cross_check: bool = False,
    noise_input: bool = False,
    aggregation_scale: float = 1.0,
    schedule: str = "step",
    saturated: int = 0,
    middlebury_scenes: Sequence[str] = MIDDLEBURY_TRAINING,
    range_window: int = RANGE_WINDOW,
    cosine: bool = True,
    weak_features: Sequence[str] = (),
    steps: int | None = None,
    steep: int = 0,
    pseudo: Sequence[str | Path] = (),
    pseudo_pixels: int | None = None,
    members: int = 1,
    noisy: int = 0,
    noise_adaptive: tuple[float, float, float] | None = None,
    name: str | None = None,
    log=print,
) -> dict:
    """Train a fusion classifier on the cells of ``model_name`` (a model of
    ``DEEPSIM_MODELS_DIR``) and record it (file, SHA-256, inputs, training data, WTA check): one
    that reads the model's cosine as ``<model>-fusion.onnx`` in the model's card; one that reads
    none (``cosine=False``) as a fusion model of its own, ``name`` (default ``fusion``:
    ``fit``). ``pseudo``: pseudo-labelled pairs (``training.data.pseudo`` files, or folders of
    them), ``pseudo_pixels`` pixels each (default ``pixels``)."""
    extra = pseudo_pairs(pseudo)
    spec = FusionSpec(
        windows=windows,
        census=census,
        bt=bt,
        aggregated=aggregated,
        directions=directions,
        prune=prune,
        aggregate_cosine=aggregate_cosine,
        sgm_directions=sgm_directions,
        cross_check=cross_check,
        range_window=range_window,
        cosine=cosine,
        noise_input=noise_input,
        penalties=aggregation_penalties(aggregation_scale),
        noise_adaptive=ramp(*noise_adaptive) if noise_adaptive else None,
    )
    command = (
        f"python -m training fuse --model {model_name} --scenes {scenes} "
        + (f"--steps {steps} " if steps is not None else f"--minutes {minutes} ")
        + f"--hidden {hidden} --pixels {pixels} "
        + (f"--middlebury-pixels {middlebury_pixels} " if middlebury_pixels is not None else "")
        + f"--check-scenes {check_scenes} --sgm-directions {sgm_directions} "
        + f"--aggregated {' '.join(map(str, aggregated))} "
        + ("--windows" + "".join(f" {w}" for w in windows) + " " if tuple(windows) != FUSION_WINDOWS else "")
        + (f"--census {' '.join(map(str, census))} " if census else "")
        + ("--bt " if bt else "")
        + f"--directions {directions} --prune {prune}"
        + (" --aggregate-cosine" if aggregate_cosine else "")
        + (" --cross-check" if cross_check else "")
        + (" --noise-input" if noise_input else "")
        + (f" --aggregation-scale {aggregation_scale}" if aggregation_scale != 1.0 else "")
        + (f" --seed {seed}" if seed else "")
        + (f" --schedule {schedule}" if schedule != "step" else "")
        + (f" --saturated {saturated}" if saturated else "")
        + (f" --steep {steep}" if steep else "")
        + (f" --noisy {noisy}" if noisy else "")
        + (" --noise-adaptive " + " ".join(f"{v:g}" for v in noise_adaptive) if noise_adaptive else "")
        + (f" --range-window {range_window}" if range_window != RANGE_WINDOW else "")
        + ("" if cosine else " --without-cosine")
        + (f" --weak-features {' '.join(map(str, weak_features))}" if weak_features else "")
        + (
            f" --middlebury-scenes {' '.join(middlebury_scenes)}"
            if tuple(middlebury_scenes) != MIDDLEBURY_TRAINING
            else ""
        )
        + ("" if middlebury_root else " --middlebury ''")
        + (f" --pseudo {' '.join(map(str, pseudo))}" if pseudo else "")
        + (f" --pseudo-pixels {pseudo_pixels}" if pseudo and pseudo_pixels is not None else "")
        + (f" --members {members}" if members != 1 else "")
        + (f" --name {name}" if name is not None else "")
    )
    return fit(
        model_name,
        registry.models_dir(),
        spec,
        middlebury_root,
        scenes,
        minutes,
        hidden,
        pixels,
        seed=seed,
        cache=cache,
        check_scenes=check_scenes,
        middlebury_pixels=middlebury_pixels,
        command=command,
        schedule=schedule,
        saturated=saturated,
        middlebury_scenes=middlebury_scenes,
        weak_features=weak_features,
        steps=steps,
        steep=steep,
        extra=extra,
        extra_pixels=pseudo_pixels,
        members=members,
        noisy=noisy,
        fusion_name=name,
        log=log,
    )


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


def fit(
    model_name: str,
    root: Path,
    spec: FusionSpec,
    middlebury_root: str | None,
    scenes: int,
    minutes: float,
    hidden: int,
    pixels: int,
    seed: int = 0,
    cache: str | None = None,
    check_scenes: int = 4,
    middlebury_pixels: int | None = None,
    extra: Sequence[StereoSample] = (),
    extra_pixels: int | None = None,
    command: str = "",
    schedule: str = "step",
    saturated: int = 0,
    middlebury_scenes: Sequence[str] = MIDDLEBURY_TRAINING,
    weak_features: Sequence[str | Path] = (),
    steps: int | None = None,
    steep: int = 0,
    members: int = 1,
    noisy: int = 0,
    fusion_name: str | None = None,
    log=print,
) -> dict:
    """Fit a classifier on the cells of the model ``model_name`` whose card is in ``root`` (its
    own features where ``spec`` reads the cosine; the base's recipe), adding ``extra``
    pseudo-labelled pairs to the scenes and, for each folder of ``weak_features`` (a card of the
    same model there, its feature graph less trained), the same pixels again with that graph's
    cosine (``weak_cards``). A classifier that reads the cosine is written as
    ``root/<model>-fusion.onnx`` into the model's card (replacing an earlier fusion graph); one
    that reads none as the fusion model ``fusion_name`` (default ``fusion``): its own card
    (``FUSION_ARCHITECTURE``) and graph ``root/<fusion_name>.onnx``, keeping that card's other
    entries (penalties, occlusion threshold, default) when it exists. Returns the ``fusion``
    entry. The schedule, the step budget and the Middlebury scenes are checked before any work."""
    if fusion_name is not None and spec.cosine:
        raise ValueError("a classifier that reads the cosine belongs in its feature model's card, not a fusion model")
    check_schedule(schedule)
    check_middlebury_scenes(middlebury_scenes)
    check_steps(steps)
    check_members(members)
    for what, count in (("scenes", scenes), ("saturated", saturated), ("steep", steep), ("noisy", noisy)):
        if count < 0:
            raise ValueError(f"{what} must be 0 or more scenes, not {count}")
    import torch

    torch.set_num_threads(max(1, torch.get_num_threads()))
    card = registry.get(model_name, root)
    if weak_features and not spec.cosine:
        raise ValueError("weak features give other cosines, and this spec leaves the cosine out")
    weak = weak_cards(card, weak_features)
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    # what every collection reads besides its card and generator, and what the cache records
    sampling: _Sampling = {
        "spec": spec,
        "middlebury_root": middlebury_root,
        "scenes": scenes,
        "pixels": pixels,
        "middlebury_pixels": middlebury_pixels,
        "extra": extra,
        "extra_pixels": extra_pixels,
        "saturated": saturated,
        "middlebury_scenes": middlebury_scenes,
        "steep": steep,
        "noisy": noisy,
    }
    recipe = sample_recipe(card, weak=weak, **sampling)
    if cache and Path(cache).is_file():
        x, y, names, drawn = read_cache(cache, recipe)
        log(f"samples from {cache} (drawn with seed {drawn})")
    else:
        # the weak graphs' draws take a fresh generator of the same seed: the same pixels and
        # bands, so only the cosine inputs (and the cells their pruning keeps) differ
        sources = [(card, rng, "")] + [
            (w, np.random.default_rng(seed), f" (cosine of the weak features {(w.features_sha256 or '')[:12]})")
            for w in weak
        ]
        parts = []
        for source, draw, tag in sources:
            if tag:
                log(f"the same pixels again{tag}")
            part = collect(source, rng=draw, log=log, **sampling)
            parts.append((part[0], part[1], [n + tag for n in part[2]]))
        if len(parts) == 1:  # no copy of what may be a few hundred MB
            x, y = parts[0][0], parts[0][1]
        else:
            x, y = np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
        names = [n for p in parts for n in p[2]]
        if cache:
            write_cache(cache, x, y, names, recipe, seed)
    t_collect = time.perf_counter() - t0
    log(f"{x.shape[0]} cells, {x.shape[1]} inputs, positive mass {y.mean():.3f}; collected in {t_collect:.0f} s")
    model = train_classifier(x, y, hidden, minutes, seed, schedule, log=log, steps=steps, members=members)
    check = evaluate_wta(card, model, spec, generated_scenes(check_scenes, SEED_CHECK, SEED_CHECK + 1, (256, 320)), rng)
    log(f"winner-take-all D1 on {check_scenes} generated check scenes: {check}")
    target = model_name if spec.cosine else (fusion_name or DEFAULT_FUSION_NAME)
    path = Path(root) / (f"{model_name}-fusion.onnx" if spec.cosine else f"{target}.onnx")
    export_classifier(model, path, x.shape[1])
    # parity of the exported graph against the module
    from service.inference import sessions

    probe = np.ascontiguousarray(x[:4096].T)
    with torch.no_grad():
        ref = model(torch.from_numpy(probe)).numpy()
    got = sessions.run(sessions.get_session(path, 1), {"inputs": probe})[0]
    parity = float(np.abs(got - ref).max())
    entry = card_schema.FusionEntry.model_validate(
        {
            "file": path.name,
            **spec.as_card(),
            # paths of the matcher's SGM over the fused cost: 4 measured better than 8 (the aggregated
            # inputs carry 8 paths already; docs/history/learned-cost-fusion.md)
            "sgm_directions": spec.sgm_directions or 4,
            "hidden": [members * hidden, members * hidden],
            "members": members,
            "trained_on": names,
            "weak_features": [
                {"features_sha256": w.features_sha256, "training": w.card.get("training", {})} for w in weak
            ],
            "cells": int(x.shape[0]),
            "steps": int(model.steps),
            "seconds": round(time.perf_counter() - t0, 1),
            "wta_D1_check_scenes": check,
            "check_scenes": f"{check_scenes} generated (aerial seed {SEED_CHECK}, "
            f"warped seed {SEED_CHECK + 1}), level 0",
            "parity_max_abs": parity,
            "command": command,
            "date": _dt.date.today().isoformat(),
        }
    )
    card_path = card_schema.card_path(root, target)
    if card_path.is_file():
        doc = card_schema.load(card_path)
        if doc.fusion is not None and doc.fusion.file != path.name:  # an inherited graph, replaced
            doc.files.pop(doc.fusion.file, None)
        doc.moved.pop("fused", None)  # a feature model's own classifier: its fused similarity is back
        doc.record_file(path)
        doc.fusion = entry
    else:  # a fusion model of its own, new
        doc = card_schema.CardDocument.model_validate(
            {
                "name": target,
                "architecture": card_schema.FUSION_ARCHITECTURE,
                "files": {path.name: card_schema.FileEntry.of(path)},
                "default_similarity": "fused",
                "fusion": entry,
            }
        )
    card_schema.save(doc, card_path)
    log(f"wrote {path} (parity {parity:.2e}) and recorded it in {card_path}")
    return entry.model_dump(mode="json")
