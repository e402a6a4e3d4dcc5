"""One match from files to files: read, normalise, match, write (used by the CLI and later the service)."""

from __future__ import annotations

import dataclasses
import datetime as _dt
import platform
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from service import __version__
from service.core.choices import PRECISIONS, SIMILARITIES
from service.errors import InputError
from service.inference import registry
from service.io import images, outputs
from service.pipeline.matcher import MatchConfig, MatchResult, Progress, default_range, match

SIGN_CONVENTION = (
    "left pixel (x, y) matches right pixel (x - d, y), as Middlebury and OpenCV; "
    "Pandora's disparity and MicMac's Px are -d"
)


@dataclass
class MatchRequest:
    """A pair of image files and the parameters of one match."""

    left: str
    right: str
    out_dir: str
    disp_min: int | None = None
    disp_max: int | None = None
    #: None: the model whose card says ``default`` (``ncc`` when none does)
    model: str | None = None
    #: None: the similarity the model's card names as its default (cosine when it names none)
    similarity: str | None = None
    left_mask: str | None = None
    right_mask: str | None = None
    precision: str = "fp32"


def resolve_range(width: int, disp_min: int | None, disp_max: int | None) -> tuple[int, int]:
    if (disp_min is None) != (disp_max is None):
        raise InputError("give both --disp-min and --disp-max, or neither for the default range")
    if disp_min is None:
        return default_range(width)
    return int(disp_min), int(disp_max)  # type: ignore[arg-type]


def resolve_model(model: str | None, similarity: str | None) -> tuple[str, str, registry.ModelCard | None]:
    """(model, similarity, card) of a request: unset fields take the defaults the cards name
    (the default model, then its default similarity); unknown or corrupt models raise ModelError,
    similarities a model does not ship raise InputError."""
    name = model or registry.default_model()
    if name == "ncc":
        if similarity is not None and similarity not in SIMILARITIES:
            raise InputError(f"unknown similarity {similarity!r}; choose one of {', '.join(SIMILARITIES)}")
        return name, similarity or "cosine", None
    card = registry.get(name)
    sim = similarity or card.default_similarity
    if sim not in SIMILARITIES:
        raise InputError(f"unknown similarity {sim!r}; choose one of {', '.join(SIMILARITIES)}")
    if sim not in card.similarities:
        raise InputError(f"model {name!r} does not ship the {sim} similarity; it offers {', '.join(card.similarities)}")
    return name, sim, card


def run_match(
    req: MatchRequest, config: MatchConfig | None = None, progress: Progress | None = None,
    max_pixels: int | None = None,
) -> dict:
    """Read the pair, match it, write the outputs; returns the metadata written.

    ``max_pixels`` refuses larger images from their header, before decoding.
    """
    model, similarity, card = resolve_model(req.model, req.similarity)
    req = dataclasses.replace(req, model=model, similarity=similarity)
    if req.precision not in PRECISIONS:
        raise InputError(f"unknown precision {req.precision!r}; choose one of {', '.join(PRECISIONS)}")
    if card is not None:
        card.features_for(req.precision)  # int8 asked of a model that ships none: ModelError
    config = dataclasses.replace(config or MatchConfig(), model=req.model, similarity=req.similarity,
                                 precision=req.precision)
    if card is not None and config.learned_levels is None:
        config.learned_levels = card.default_learned_levels
    t0 = time.perf_counter()
    left = images.read_image(req.left, max_pixels)
    right = images.read_image(req.right, max_pixels)
    if left.shape != right.shape:
        raise InputError(
            f"left {left.shape[1]}x{left.shape[0]} and right {right.shape[1]}x{right.shape[0]} differ in size"
        )
    lv = images.valid_pixels(left)
    rv = images.valid_pixels(right)
    if req.left_mask:
        lv &= images.read_mask(req.left_mask, left.shape)
    if req.right_mask:
        rv &= images.read_mask(req.right_mask, right.shape)
    disp_min, disp_max = resolve_range(left.shape[1], req.disp_min, req.disp_max)
    l_img = images.normalise(left.data, lv)
    r_img = images.normalise(right.data, rv)
    t_read = time.perf_counter() - t0
    result = match(l_img, r_img, disp_min, disp_max, lv, rv, config, progress)
    meta = metadata(req, config, result, left, disp_min, disp_max, card)
    meta["timings_s"]["read"] = round(t_read, 4)
    t = time.perf_counter()
    outputs.write_outputs(req.out_dir, result.disparity, result.similarity, result.occlusion, meta, left.geo_tags)
    meta["timings_s"]["write"] = round(time.perf_counter() - t, 4)
    meta["timings_s"]["total"] = round(time.perf_counter() - t0, 4)
    outputs.write_json(Path(req.out_dir) / "metadata.json", meta)
    return meta


def metadata(
    req: MatchRequest, config: MatchConfig, result: MatchResult, left: images.Image, disp_min: int, disp_max: int,
    card: registry.ModelCard | None = None,
) -> dict:
    valid = np.isfinite(result.disparity)
    return {
        "deepsim_version": __version__,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "host": platform.node(),
        "inputs": {
            "left": req.left,
            "right": req.right,
            "left_mask": req.left_mask,
            "right_mask": req.right_mask,
            "size": {"width": left.shape[1], "height": left.shape[0]},
            "dtype": str(left.data.dtype),
        },
        "model": {
            "name": req.model,
            "sha256": card.sha256 if card else None,
            "similarity": None if card is None else req.similarity,
            "precision": None if card is None else req.precision,
            "architecture": card.architecture if card else "zero-mean NCC",
        },
        "disparity_range": {"min": disp_min, "max": disp_max},
        "sign_convention": SIGN_CONVENTION,
        "levels": [lv.as_dict() for lv in result.levels],
        "parameters": config.as_dict(),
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
