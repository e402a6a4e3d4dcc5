"""One match from files to files: plan the request (``service.plan``), read and normalise the
pair, match it, write the outputs and their metadata. Used by the CLI, the worker pool and the
Celery workers alike."""

from __future__ import annotations

import datetime as _dt
import platform
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from service import __version__
from service.core import allocator
from service.core.request import FILE_FIELDS, Label, MatchRequest
from service.io import images, outputs, preview
from service.pipeline import seams
from service.pipeline.config import MatchConfig
from service.pipeline.matcher import MatchResult, Progress, match
from service.plan import Limits, MatchPlan, check_pair, plan_files

__all__ = ["MatchRequest", "Pair", "SIGN_CONVENTION", "read_pair", "run_match"]

SIGN_CONVENTION = (
    "left pixel (x, y) matches right pixel (x - d, y), as Middlebury and OpenCV; "
    "Pandora's disparity and MicMac's Px are -d"
)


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
) -> Pair:
    """Read and normalise a pair whose headers the plan step has read (``plan.pair_shape``),
    after its data step (``plan.check_pair``: one sample type, valid pixels)."""
    left = images.read_image(left_path)
    right = images.read_image(right_path)
    assert left.shape == right.shape, (left.shape, right.shape)
    lv = images.valid_pixels(left)
    rv = images.valid_pixels(right)
    if left_mask:
        lv &= images.read_mask(left_mask, left.shape)
    if right_mask:
        rv &= images.read_mask(right_mask, right.shape)
    check_pair(left.data, right.data, lv, rv)
    l_img, r_img = images.normalise_pair(left.data, right.data, lv, rv)
    return Pair(left.header, l_img, r_img, lv, rv)


def run_match(
    req: MatchRequest,
    config: MatchConfig | None = None,
    progress: Progress | None = None,
    max_pixels: int | None = None,
    label: Label = str,
    plan: MatchPlan | None = None,
) -> dict:
    """Plan the request, read the pair, match it, write the outputs; returns the metadata written.

    ``config`` is the base the request's parameters apply to (it is not modified);
    ``max_pixels`` refuses larger images from their header, before decoding; ``label`` spells
    field names in errors (``service.core.request.cli_flag`` for the command line); ``plan``:
    the request's plan where the caller has made it already (with the same ``config``).
    """
    if plan is None:
        files = {f: getattr(req, f) for f in FILE_FIELDS}
        plan = plan_files(req, files, base=config, limits=Limits(max_pixels=max_pixels), label=label)
    allocator.tune()  # freed blocks reused within the match, handed back after it (service.pipeline.memory)
    try:
        return _matched(req, plan, progress)
    finally:
        allocator.release()


def _matched(req: MatchRequest, plan: MatchPlan, progress: Progress | None) -> dict:
    """``run_match`` once planned: read, match, write."""
    config = plan.config
    seams.remove_stale_folders()  # what a killed match left on disk (its kept costs: gigabytes)
    t0 = time.perf_counter()
    pair = read_pair(req.left, req.right, req.left_mask, req.right_mask)
    left, lv, rv = pair.left, pair.left_valid, pair.right_valid
    assert left.shape == plan.shape, (left.shape, plan.shape)  # the headers told the truth
    l_img = pair.left_grey if req.preview else None
    disp_min, disp_max = plan.disp_min, plan.disp_max
    t_read = time.perf_counter() - t0
    # match() holds the only references to the grey images (the preview's excepted), so it
    # frees them once its pyramid is built
    grey = [pair.left_grey, pair.right_grey]
    del pair
    result = match(grey.pop(0), grey.pop(0), disp_min, disp_max, lv, rv, config, progress, levels=plan.pyramid_levels())
    meta = metadata(req, plan, result, left)
    meta["timings_s"]["read"] = round(t_read, 4)
    t = time.perf_counter()
    outputs.write_outputs(req.out_dir, result.disparity, result.similarity, result.occlusion, meta, left.geo_tags)
    meta["timings_s"]["write"] = round(time.perf_counter() - t, 4)
    if l_img is not None:
        t = time.perf_counter()
        title = f"{plan.model}" + (f" {plan.similarity}" if plan.similarity else "") + f", range {disp_min}..{disp_max}"
        preview.render(
            Path(req.out_dir) / "preview.png", l_img, result.disparity, result.similarity, result.occlusion, title
        )
        meta["outputs"]["preview.png"] = "the left image, disparity (px), similarity and occlusion, for looking"
        meta["timings_s"]["preview"] = round(time.perf_counter() - t, 4)
    meta["timings_s"]["total"] = round(time.perf_counter() - t0, 4)
    outputs.write_json(Path(req.out_dir) / "metadata.json", meta)
    return meta


def metadata(req: MatchRequest, plan: MatchPlan, result: MatchResult, left: images.Header) -> dict:
    """metadata.json: the inputs as the client named them, what ran (the plan, as planned, and
    each level as matched), the conventions, the outputs, statistics and timings."""
    valid = np.isfinite(result.disparity)
    config, learned = plan.config, plan.similarity is not None
    # a served request shows its inputs as the client named them, and no server path or host
    shown = req.shown if req.shown is not None else {}
    files = {f: shown.get(f) if req.shown is not None else getattr(req, f) for f in FILE_FIELDS}
    model = {
        "name": plan.model,
        "sha256": plan.sha256,
        "similarity": plan.similarity,
        "precision": config.precision if learned else None,
        "architecture": plan.architecture,
        # what ran at the learned levels (the coarser ones run NCC: ``levels``)
        "runs": plan.runs,
    }
    if plan.deprecated:
        model["deprecated"] = plan.deprecated
    return {
        "deepsim_version": __version__,
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        **({} if req.shown is not None else {"host": platform.node()}),
        "inputs": {
            **files,
            "size": {"width": left.shape[1], "height": left.shape[0]},
            "dtype": str(left.dtype),
        },
        "model": model,
        "plan": plan.as_dict(),
        "disparity_range": {"min": plan.disp_min, "max": plan.disp_max},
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
