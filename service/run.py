"""One match from files to files: resolve the request against the model cards, read and
normalise the pair, match it, write the outputs and their metadata. Used by the CLI, the worker
pool and the Celery workers alike."""

from __future__ import annotations

import dataclasses
import datetime as _dt
import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from service import __version__
from service.core import allocator
from service.core.request import (
    FILE_FIELDS,
    Label,
    MatchParams,
    MatchRequest,
    RequestError,
    check_range,
    default_range,
)
from service.core.settings import get_settings
from service.inference import registry
from service.io import images, outputs, preview
from service.pipeline import memory, seams
from service.pipeline.matcher import MatchConfig, MatchResult, Progress, match

__all__ = [
    "MatchRequest",
    "Resolved",
    "SIGN_CONVENTION",
    "config_for",
    "estimate_for",
    "estimate_match",
    "resolve",
    "resolve_model",
    "resolve_range",
    "run_match",
]

SIGN_CONVENTION = (
    "left pixel (x, y) matches right pixel (x - d, y), as Middlebury and OpenCV; "
    "Pandora's disparity and MicMac's Px are -d"
)


def resolve_range(width: int, disp_min: int | None, disp_max: int | None, label: Label = str) -> tuple[int, int]:
    """The request's range checked against the image width, or the default range."""
    if disp_min is None or disp_max is None:
        return default_range(width)
    check_range(width, disp_min, disp_max, label)
    return int(disp_min), int(disp_max)


@dataclass(frozen=True)
class Resolved:
    """A request's model, similarity and card after the defaults the cards name; ``deprecated``
    says what an old spelling now means (None for a current one)."""

    model: str
    similarity: str
    card: registry.ModelCard | None
    deprecated: str | None = None


def resolve(params: MatchParams) -> Resolved:
    """The request's model and similarity: unset fields take the defaults the cards name (the
    default model, then its default similarity); a similarity the model's card says has moved to
    a model of its own (``moved``: ``msaff`` with ``fused`` is now ``fusion``) runs that model,
    saying so in ``deprecated``. Unknown or corrupt models raise ModelError; a similarity or
    precision the model does not ship raises RequestError naming the field."""
    name = params.model or registry.default_model()
    if name == "ncc":
        if params.precision != "fp32":
            raise RequestError.one(
                "precision",
                f"model ncc runs no feature graph, so precision {params.precision} would change nothing; "
                "use precision fp32 (or a model with an int8 graph: msaff)",
            )
        return Resolved(name, params.similarity or "cosine", None)
    card = registry.get(name)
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
        name, card = new, registry.get(new)
        sim = card.default_similarity
    if sim not in card.similarities:
        raise RequestError.one(
            "similarity", f"model {name!r} does not ship the {sim} similarity; it offers {', '.join(card.similarities)}"
        )
    try:
        card.check_precision(sim, params.precision)
    except registry.ModelError as exc:
        raise RequestError.one("precision", str(exc)) from None
    return Resolved(name, sim, card, deprecated)


def resolve_model(params: MatchParams) -> tuple[str, str, registry.ModelCard | None]:
    """(model, similarity, card) of a request (``resolve``, without the deprecation note)."""
    r = resolve(params)
    return r.model, r.similarity, r.card


def config_for(params: MatchParams, base: MatchConfig | None = None) -> MatchConfig:
    """The matcher's configuration for ``params``: ``base`` (default: MatchConfig() with the
    service's ``DEEPSIM_COST_CACHE_MB``) with the resolved model, similarity and precision, the
    levels and the penalty overrides asked for, and the card's default learned levels where
    neither names them. ``base`` is not modified."""
    return _config_and_card(params, base)[0]


def _config_and_card(params: MatchParams, base: MatchConfig | None = None) -> tuple[MatchConfig, Resolved]:
    resolved = resolve(params)
    model, similarity, card = resolved.model, resolved.similarity, resolved.card
    base = base or MatchConfig(cost_cache_mb=get_settings().cost_cache_mb)
    learned = params.learned_levels if params.learned_levels is not None else base.learned_levels
    if learned is None and card is not None:
        learned = card.default_learned_levels
    changes: dict[str, Any] = dict(
        model=model, similarity=similarity, precision=params.precision, learned_levels=learned
    )
    if params.levels is not None:
        changes["levels"] = params.levels
    changes.update(params.penalty_overrides())
    return dataclasses.replace(base, **changes), resolved


def estimate_for(
    params: MatchParams, shape: tuple[int, int], base: MatchConfig | None = None, label: Label = str
) -> dict:
    """The pre-flight estimate of matching a pair of ``shape`` (H, W) with ``params``: peak
    resident memory (MiB), seconds and the planned levels (``service.pipeline.memory``)."""
    disp_min, disp_max = resolve_range(shape[1], params.disp_min, params.disp_max, label)
    return memory.estimate(shape, disp_min, disp_max, config_for(params, base)).as_dict()


def estimate_match(
    req: MatchRequest, config: MatchConfig | None = None, max_pixels: int | None = None, label: Label = str
) -> dict:
    """The pre-flight estimate of ``run_match(req, config)``, from the images' headers only
    (nothing decoded, nothing matched)."""
    h, w = images.probe(req.left, max_pixels)
    rh, rw = images.probe(req.right, max_pixels)
    if (rh, rw) != (h, w):
        raise RequestError.one("right", f"left {w}x{h} and right {rw}x{rh} differ in size")
    return estimate_for(req, (h, w), config, label)


@dataclass(frozen=True)
class Pair:
    """A pair as the matcher takes it: grey images normalised together (0..1), valid masks."""

    #: the left image's header (its native samples are not kept)
    left: images.Header
    left_grey: np.ndarray
    right_grey: np.ndarray
    left_valid: np.ndarray
    right_valid: np.ndarray


def read_pair(
    left_path: str | Path,
    right_path: str | Path,
    left_mask: str | Path | None = None,
    right_mask: str | Path | None = None,
    max_pixels: int | None = None,
) -> Pair:
    """Read, check and normalise a pair; ``RequestError`` (naming the field) for pairs of other
    sizes or sample types, and for masks that do not fit."""
    left = images.read_image(left_path, max_pixels)
    right = images.read_image(right_path, max_pixels)
    if left.shape != right.shape:
        raise RequestError.one(
            "right", f"left {left.shape[1]}x{left.shape[0]} and right {right.shape[1]}x{right.shape[0]} differ in size"
        )
    lv = images.valid_pixels(left)
    rv = images.valid_pixels(right)
    if left_mask:
        lv &= images.read_mask(left_mask, left.shape)
    if right_mask:
        rv &= images.read_mask(right_mask, right.shape)
    if left.data.dtype != right.data.dtype:
        raise RequestError.one(
            "right", f"left is {left.data.dtype} but right is {right.data.dtype}; the pair must have one sample type"
        )
    l_img, r_img = images.normalise_pair(left.data, right.data, lv, rv)
    return Pair(left.header, l_img, r_img, lv, rv)


def run_match(
    req: MatchRequest,
    config: MatchConfig | None = None,
    progress: Progress | None = None,
    max_pixels: int | None = None,
    label: Label = str,
) -> dict:
    """Read the pair, match it, write the outputs; returns the metadata written.

    ``config`` is the base the request's parameters apply to (it is not modified);
    ``max_pixels`` refuses larger images from their header, before decoding; ``label`` spells
    field names in errors (``service.core.request.cli_flag`` for the command line).
    """
    config, resolved = _config_and_card(req, config)
    card = resolved.card
    allocator.return_large_blocks()  # the peak follows what the match holds (service.pipeline.memory)
    seams.remove_stale_folders()  # what a killed match left on disk (its kept costs: gigabytes)
    t0 = time.perf_counter()
    pair = read_pair(req.left, req.right, req.left_mask, req.right_mask, max_pixels)
    left, lv, rv = pair.left, pair.left_valid, pair.right_valid
    l_img = pair.left_grey if req.preview else None
    disp_min, disp_max = resolve_range(left.shape[1], req.disp_min, req.disp_max, label)
    t_read = time.perf_counter() - t0
    # match() holds the only references to the grey images (the preview's excepted), so it
    # frees them once its pyramid is built
    grey = [pair.left_grey, pair.right_grey]
    del pair
    result = match(grey.pop(0), grey.pop(0), disp_min, disp_max, lv, rv, config, progress)
    meta = metadata(req, config, result, left, disp_min, disp_max, card)
    if resolved.deprecated:
        meta["model"]["deprecated"] = resolved.deprecated
    meta["timings_s"]["read"] = round(t_read, 4)
    t = time.perf_counter()
    outputs.write_outputs(req.out_dir, result.disparity, result.similarity, result.occlusion, meta, left.geo_tags)
    meta["timings_s"]["write"] = round(time.perf_counter() - t, 4)
    if l_img is not None:
        t = time.perf_counter()
        title = f"{config.model}" + (f" {config.similarity}" if card else "") + f", range {disp_min}..{disp_max}"
        preview.render(
            Path(req.out_dir) / "preview.png", l_img, result.disparity, result.similarity, result.occlusion, title
        )
        meta["outputs"]["preview.png"] = "the left image, disparity (px), similarity and occlusion, for looking"
        meta["timings_s"]["preview"] = round(time.perf_counter() - t, 4)
    meta["timings_s"]["total"] = round(time.perf_counter() - t0, 4)
    outputs.write_json(Path(req.out_dir) / "metadata.json", meta)
    return meta


def metadata(
    req: MatchRequest,
    config: MatchConfig,
    result: MatchResult,
    left: images.Header,
    disp_min: int,
    disp_max: int,
    card: registry.ModelCard | None = None,
) -> dict:
    valid = np.isfinite(result.disparity)
    # a served request shows its inputs as the client named them, and no server path or host
    shown = req.shown if req.shown is not None else {}
    files = {f: shown.get(f) if req.shown is not None else getattr(req, f) for f in FILE_FIELDS}
    return {
        "deepsim_version": __version__,
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        **({} if req.shown is not None else {"host": platform.node()}),
        "inputs": {
            **files,
            "size": {"width": left.shape[1], "height": left.shape[0]},
            "dtype": str(left.dtype),
        },
        "model": {
            "name": config.model,
            "sha256": card.sha256 if card else None,
            "similarity": None if card is None else config.similarity,
            "precision": None if card is None else config.precision,
            "architecture": card.architecture if card else "zero-mean NCC",
            # what ran at the learned levels (the coarser ones run NCC: ``levels``)
            "runs": card.runs(config.similarity, config.precision) if card else {"costs": ["ncc"], "networks": []},
        },
        "disparity_range": {"min": disp_min, "max": disp_max},
        "sign_convention": SIGN_CONVENTION,
        "levels": [lv.as_dict() for lv in result.levels],
        "parameters": config.as_dict(),
        "kernels": result.kernels,
        "outputs": {
            "disparity.tif": "float32 pixels, NaN only at nodata input",
            "similarity.tif": "float32 in [0, 1] at the chosen disparity",
            "occlusion.tif": "uint8, 1 = occluded (left-right check failed or no right pixel), 0 = matched",
        },
        "statistics": {
            "valid_pixels": int(valid.sum()),
            "occluded_pixels": int(result.occlusion.sum()),
            "mismatched_pixels": int(result.mismatch.sum()),
        },
        "timings_s": {k: round(v, 4) for k, v in result.timings.items()},
    }
