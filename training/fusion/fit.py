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
from service.pipeline.matching_cost.fusion.inputs import RANGE_WINDOW
from service.pipeline.matching_cost.fusion.spec import FUSION_WINDOWS, FusionSpec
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
