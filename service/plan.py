"""The plan step: a match request checked once, before any compute (after Pandora's check_conf).

``plan`` takes the request's parameters and the pair's size and gives a ``MatchPlan``: the model,
similarity and precision that will run (the cards' defaults applied, an old spelling mapped),
the disparity range, every pyramid level with the cost it runs, the matcher's configuration and
the pre-flight estimate. ``plan_files`` reads the image headers first. The command line
(``--estimate`` too), the API before it queues and the worker all call them, so a request is
refused in one place, by one entry of ``service.core.refusals.REFUSALS``; the checks that need
the pixels are ``check_pair`` (the data step). ``run_match`` writes the plan into metadata.json
as it is.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from service.core.refusals import Refused
from service.core.request import Label, MatchParams, default_range
from service.core.settings import Settings, get_settings
from service.errors import InputError
from service.inference import registry
from service.io import images
from service.pipeline import memory, pyramid
from service.pipeline.config import MatchConfig
from service.pipeline.matcher import level_plan

__all__ = ["Limits", "MatchPlan", "PlannedLevel", "Resolved", "check_pair", "config_for", "plan", "plan_files"]


@dataclass(frozen=True)
class Limits:
    """What a caller may run: images up to ``max_pixels`` per image and matches whose estimated
    peak is at most ``memory_mb`` (None: no limit); ``too_large_hint`` follows the refusal of
    an image over the pixel limit (where to send it instead)."""

    max_pixels: int | None = None
    memory_mb: float | None = None
    too_large_hint: str = ""


@dataclass(frozen=True)
class Resolved:
    """A request's model, similarity and card after the defaults the cards name; ``deprecated``
    says what an old spelling now means (None for a current one)."""

    model: str
    similarity: str
    card: registry.ModelCard | None
    deprecated: str | None = None


@dataclass(frozen=True)
class PlannedLevel:
    """One pyramid level as planned: scale 1/2^index, its size and range (level pixels) and the
    cost it runs (``ncc:3x3``, ``fusion/fused``, ``msaff/cosine/int8``)."""

    index: int
    shape: tuple[int, int]
    disp_min: int
    disp_max: int
    matcher: str
    cost: str


@dataclass(frozen=True)
class MatchPlan:
    """What a match will run, checked; JSON as ``as_dict`` (metadata.json's ``plan``)."""

    model: str
    #: the learned similarity at the learned levels (None for ncc, which runs none)
    similarity: str | None
    #: the feature graph's precision (None where no feature graph runs)
    precision: str | None
    architecture: str
    #: SHA-256 of each of the model's files (None for ncc)
    sha256: dict[str, str] | None
    #: what runs at the learned levels: ``costs`` and ONNX ``networks``
    runs: dict[str, list[str]]
    #: whether a feature network runs at any level
    feature_graph: bool
    #: (height, width) of the full-resolution images, pixels
    shape: tuple[int, int]
    disp_min: int
    disp_max: int
    #: whether the range is the request's (False: the default range of the width)
    range_given: bool
    levels: tuple[PlannedLevel, ...]
    #: peak_memory_mb, seconds and the levels behind them (``service.pipeline.memory``)
    estimate: dict[str, Any]
    config: MatchConfig
    #: what an old spelling of the request now means
    deprecated: str | None = None
    #: request fields that change nothing for this model, with why
    ignored: dict[str, str] = field(default_factory=dict)

    def pyramid_levels(self) -> list[pyramid.Level]:
        """The levels as the matcher takes them (coarsest first)."""
        return [pyramid.Level(lv.index, lv.shape, lv.matcher, lv.disp_min, lv.disp_max) for lv in self.levels]

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["config"] = self.config.as_dict()
        return d


def resolve(params: MatchParams) -> Resolved:
    """The request's model and similarity: unset fields take the defaults the cards name (the
    default model, then its default similarity); a similarity the model's card says has moved to
    a model of its own (``moved``: ``msaff`` with ``fused`` is now ``fusion``) runs that model,
    saying so in ``deprecated``. Refused (unknown-model, similarity-not-shipped,
    precision-not-shipped, precision-without-graph) where they cannot run; a broken models
    folder raises ``registry.ModelsBroken`` (the server's fault)."""
    name = params.model or registry.default_model()
    if name == "ncc":
        if params.precision != "fp32":
            raise Refused(
                "precision-without-graph",
                "precision",
                f"model ncc runs no feature graph, so precision {params.precision} would change nothing; "
                "use precision fp32 (or a model with an int8 graph: msaff)",
            )
        return Resolved(name, params.similarity or "cosine", None)
    card = _card(name)
    sim = params.similarity or card.default_similarity
    deprecated = None
    if sim in card.moved:
        new = card.moved[sim]
        spelt = f"model {name}" + (f" with similarity {sim}" if params.similarity else "")
        deprecated = (
            f"{spelt} is the old spelling of model {new} (hand-crafted costs fused by a classifier; "
            f"no {card.architecture} network runs in it): name model {new}, or no model for the default"
            + ("" if params.similarity else f"; model {name} alone will mean similarity cosine in a later release")
        )
        name, card = new, _card(new)
        sim = card.default_similarity
    if sim not in card.similarities:
        raise Refused(
            "similarity-not-shipped",
            "similarity",
            f"model {name!r} does not ship the {sim} similarity; it offers {', '.join(card.similarities)}",
        )
    if params.precision != "fp32":
        if not card.runs_features(sim):
            raise Refused(
                "precision-without-graph", "precision", str(registry.no_feature_graph(name, params.precision))
            )
        if params.precision not in card.precisions:
            raise Refused(
                "precision-not-shipped",
                "precision",
                f"model {name!r} ships no {params.precision} graph; it offers {', '.join(card.precisions)}",
            )
    return Resolved(name, sim, card, deprecated)


def _card(name: str) -> registry.ModelCard:
    try:
        return registry.get(name)
    except registry.ModelError as exc:
        if exc.server_side:
            raise
        raise Refused("unknown-model", "model", str(exc)) from None


def config_for(params: MatchParams, base: MatchConfig | None = None, resolved: Resolved | None = None) -> MatchConfig:
    """The matcher's configuration for ``params``: ``base`` (default: MatchConfig() with the
    service's ``DEEPSIM_COST_CACHE_MB``) with the resolved model, similarity and precision, the
    levels and the penalty overrides asked for, and the card's default learned levels where
    neither names them. ``base`` is not modified."""
    resolved = resolved or resolve(params)
    base = base or MatchConfig(cost_cache_mb=get_settings().cost_cache_mb)
    learned = params.learned_levels if params.learned_levels is not None else base.learned_levels
    if learned is None and resolved.card is not None:
        learned = resolved.card.default_learned_levels
    changes: dict[str, Any] = dict(
        model=resolved.model, similarity=resolved.similarity, precision=params.precision, learned_levels=learned
    )
    if params.levels is not None:
        changes["levels"] = params.levels
    changes.update(params.penalty_overrides())
    return dataclasses.replace(base, **changes)


def disparity_range(width: int, disp_min: int | None, disp_max: int | None, label: Label = str) -> tuple[int, int]:
    """The request's range checked against the image width (range-outside, range-too-wide), or
    the default range. The schema has checked that both ends are given and in order."""
    if disp_min is None or disp_max is None:
        return default_range(width)
    for name, d in (("disp_min", disp_min), ("disp_max", disp_max)):
        if abs(d) >= width:
            raise Refused(
                "range-outside",
                name,
                f"{label(name)} {d} is not inside the image: |d| must be under the width {width} px",
            )
    if disp_max - disp_min >= width:
        raise Refused(
            "range-too-wide",
            "disp_max",
            f"disparity range [{disp_min}, {disp_max}] is wider than the image "
            f"({width} px): no right pixel could match most of it",
        )
    return int(disp_min), int(disp_max)


def plan(
    params: MatchParams,
    shape: tuple[int, int],
    *,
    settings: Settings | None = None,
    base: MatchConfig | None = None,
    limits: Limits = Limits(),
    label: Label = str,
    resolved: Resolved | None = None,
) -> MatchPlan:
    """The plan of matching a pair of ``shape`` (H, W) with ``params``; ``Refused`` (naming the
    field, spelt by ``label``) when it cannot run. ``base``: the configuration the request's
    fields apply to (default: MatchConfig() with ``settings``' cost cache); ``resolved``: the
    request's ``resolve``, where the caller has it."""
    resolved = resolved or resolve(params)
    if base is None:
        base = MatchConfig(cost_cache_mb=(settings or get_settings()).cost_cache_mb)
    config = config_for(params, base, resolved)
    card = resolved.card
    disp_min, disp_max = disparity_range(shape[1], params.disp_min, params.disp_max, label)
    levels = level_plan(config, shape, disp_min, disp_max)
    estimate = memory.estimate(shape, disp_min, disp_max, config, levels).as_dict()
    if limits.memory_mb is not None and estimate["peak_memory_mb"] > limits.memory_mb:
        raise Refused(
            "too-much-memory",
            None,
            f"this match needs about {estimate['peak_memory_mb']:.0f} MiB, more than a worker may use "
            f"({limits.memory_mb:g} MiB, DEEPSIM_WORKER_MEMORY_MB); narrow the disparity range or split the image",
            estimate=estimate,
        )
    learned = any(lv.matcher != "ncc" for lv in levels)
    ignored = {}
    if card is None:
        if params.similarity is not None:
            ignored["similarity"] = "model ncc runs no learned similarity"
        if params.learned_levels is not None:
            ignored["learned_levels"] = "model ncc runs NCC at every level"
    planned = tuple(
        PlannedLevel(lv.index, lv.shape, lv.disp_min, lv.disp_max, lv.matcher, _cost_id(lv, config)) for lv in levels
    )
    features = card is not None and learned and card.runs_features(config.similarity)
    return MatchPlan(
        model=config.model,
        similarity=config.similarity if card is not None else None,
        precision=config.precision if features else None,
        architecture=card.architecture if card else "zero-mean NCC",
        sha256=card.sha256 if card else None,
        runs=card.runs(config.similarity, config.precision) if card else {"costs": ["ncc"], "networks": []},
        feature_graph=features,
        shape=(int(shape[0]), int(shape[1])),
        disp_min=disp_min,
        disp_max=disp_max,
        range_given=params.disp_min is not None,
        levels=planned,
        estimate=estimate,
        config=config,
        deprecated=resolved.deprecated,
        ignored=ignored,
    )


def _cost_id(level: pyramid.Level, config: MatchConfig) -> str:
    if level.matcher == "ncc":
        w = config.ncc_window(level.index)
        return f"ncc:{w}x{w}"
    cost = f"{level.matcher}/{config.similarity}"
    return cost + (f"/{config.precision}" if config.precision != "fp32" else "")


def pair_shape(
    files: Mapping[str, str | Path | None], limits: Limits = Limits(), label: Label = str
) -> tuple[int, int]:
    """The headers step: (height, width) of the pair read from the headers of ``files`` (left,
    right and the optional masks; nothing decoded). Refused: not-an-image, image-too-large
    (``limits.max_pixels``), size-mismatch, mask-size."""
    shapes = {}
    for name, path in files.items():
        if path is None or path == "":
            continue
        try:
            shapes[name] = images.probe(path)
        except InputError as exc:
            raise Refused("not-an-image", name, str(exc)) from None
    h, w = shapes["left"]
    for name in ("left", "right"):
        fh, fw = shapes[name]
        if limits.max_pixels is not None and fh * fw > limits.max_pixels:
            raise Refused(
                "image-too-large",
                name,
                f"{label(name)} is {fw}x{fh} ({fh * fw / 1e6:.1f} MP), over the "
                f"limit of {limits.max_pixels / 1e6:.1f} MP{limits.too_large_hint}",
            )
    if shapes["right"] != (h, w):
        rh, rw = shapes["right"]
        raise Refused(
            "size-mismatch", "right", f"left {w}x{h} and right {rw}x{rh} differ in size; the pair must have one size"
        )
    for name in ("left_mask", "right_mask"):
        if name in shapes and shapes[name] != (h, w):
            mh, mw = shapes[name]
            raise Refused("mask-size", name, f"{label(name)} is {mw}x{mh} but the images are {w}x{h}")
    return h, w


def plan_files(
    params: MatchParams,
    files: Mapping[str, str | Path | None],
    *,
    settings: Settings | None = None,
    base: MatchConfig | None = None,
    limits: Limits = Limits(),
    label: Label = str,
) -> MatchPlan:
    """``plan`` for the pair in ``files`` (field -> path), from their headers (``pair_shape``):
    the model first, as Pandora checks its configuration before its data."""
    resolved = resolve(params)
    shape = pair_shape(files, limits, label)
    return plan(params, shape, settings=settings, base=base, limits=limits, label=label, resolved=resolved)


def check_pair(left: np.ndarray, right: np.ndarray, left_valid: np.ndarray, right_valid: np.ndarray) -> None:
    """The data step, on the decoded pair: one sample type (sample-type-mismatch) and a valid
    pixel in each view once its mask applies (no-valid-pixel)."""
    if left.dtype != right.dtype:
        raise Refused(
            "sample-type-mismatch",
            "right",
            f"left is {left.dtype} but right is {right.dtype}; the pair must have one sample type",
        )
    for name, valid in (("left", left_valid), ("right", right_valid)):
        if not valid.any():
            raise Refused("no-valid-pixel", name, f"the {name} image has no valid pixel (all nodata, or masked out)")
