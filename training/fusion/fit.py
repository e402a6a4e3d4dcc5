"""Fit a fusion classifier and record it: ``fuse`` (the ``python -m training fuse`` command) and
``fit`` (collect or read the samples, train, check, export, write the card)."""

from __future__ import annotations

import datetime as _dt
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from service.inference import card as card_schema
from service.inference import registry
from service.pipeline.matching_cost.fusion.spec import FusionSpec
from service.pipeline.noise import ramp
from training.data.sample import StereoSample
from training.fusion.cache import Sampling, read_cache, sample_recipe, write_cache
from training.fusion.classifier import (
    check_members,
    check_schedule,
    check_steps,
    evaluate_wta,
    export_classifier,
    train_classifier,
)
from training.fusion.recipe import FuseRecipe
from training.fusion.samples import aggregation_penalties, collect
from training.fusion.scenes import (
    MIDDLEBURY_TRAINING,
    SEED_CHECK,
    check_middlebury_scenes,
    generated_scenes,
    pseudo_pairs,
)

#: the fusion model a classifier that reads no cosine is written as (``fit``'s ``fusion_name``)
DEFAULT_FUSION_NAME = "fusion"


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


def fuse(recipe: FuseRecipe, cache: str | None = None, log=print) -> dict:
    """Train a fusion classifier as ``recipe`` says, on the cells of its model (a model of
    ``DEEPSIM_MODELS_DIR``), and record it (file, SHA-256, inputs, training data, WTA check, the
    recipe and its command): one that reads the model's cosine as ``<model>-fusion.onnx`` in the
    model's card; one that reads none as a fusion model of its own, ``recipe.name`` (default
    ``fusion``: ``fit``). ``cache``: samples on disk (``cache.read_cache``)."""
    r = recipe
    spec = FusionSpec(
        windows=r.windows,
        census=r.census,
        bt=r.bt,
        aggregated=r.aggregated,
        directions=r.directions,
        prune=r.prune,
        aggregate_cosine=r.aggregate_cosine,
        sgm_directions=r.sgm_directions,
        cross_check=r.cross_check,
        range_window=r.range_window,
        cosine=r.cosine,
        noise_input=r.noise_input,
        penalties=aggregation_penalties(r.aggregation_scale),
        noise_adaptive=ramp(*r.noise_adaptive) if r.noise_adaptive else None,
    )
    return fit(
        r.model,
        registry.models_dir(),
        spec,
        r.middlebury,
        r.scenes,
        r.minutes,
        r.hidden,
        r.pixels,
        seed=r.seed,
        cache=cache,
        check_scenes=r.check_scenes,
        middlebury_pixels=r.middlebury_pixels,
        command=r.command(),
        recipe=r.recorded(),
        schedule=r.schedule,
        saturated=r.saturated,
        middlebury_scenes=r.middlebury_scenes,
        weak_features=r.weak_features,
        steps=r.steps,
        steep=r.steep,
        extra=pseudo_pairs(r.pseudo),
        extra_pixels=r.pseudo_pixels,
        members=r.members,
        noisy=r.noisy,
        fusion_name=r.name,
        log=log,
    )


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
    recipe: dict | None = None,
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
    sampling: Sampling = {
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
            **({"recipe": recipe} if recipe is not None else {}),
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
