"""Checkpoint selection by what the matcher needs: bad-1 near depth jumps, before and after SGM.

JP with one random negative says little about foreground fattening (98% on cones while the
errors near jumps stand). Here a checkpoint's cosine fills a dense cost volume (cost
(1 - cos) / 2, as the pipeline's, over the truth's range +- 2 px) on the generated validation set
and the training scenes (tsukuba, venus, teddy; never cones), and is scored by

- winner-take-all bad-1 (% of non-occluded known pixels more than 1 px off), and
- bad-1 after the pipeline's own 8-path SGM (``service.pipeline.sgm``) with the shipped card's
  cosine penalties (edge-adaptive on the left image; references take their own: the matcher's
  NCC defaults, a model's card),

each over all pixels and by distance to the nearest real depth jump (a step of more than 2 px
between adjacent pixels): 0-3, 3-8, 8-16 and over 16 px. Pipeline costs (``ncc``, a shipped
model's cosine) are scored the same way as references. The checkpoint with the lowest mean
after-SGM bad-1 over the two sets is the pick.

Run: ``python -m training select runs/NAME [--reference ncc msaff]``.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.ndimage import distance_transform_edt

from service.pipeline import matching_cost
from service.pipeline.sgm import Penalties, aggregate
from service.pipeline.volume import INVALID, INVALID_THRESHOLD, BandedVolume
from training.data.sample import StereoSample

#: distance-to-jump bands, px: [lo, hi)
BANDS = ((0, 3), (3, 8), (8, 16), (16, None))
TRAINING_SCENES = ("tsukuba", "venus", "teddy")
#: fallback penalties when no card gives the cosine's (cost units of (1 - cos) / 2)
DEFAULT_PENALTIES = Penalties.edge_adaptive(0.4, 2.0, beta=0.02, floor=0.1)

CostFn = Callable[[StereoSample, int, int], np.ndarray]


def jump_distance(disparity: np.ndarray, step: float = 2.0) -> np.ndarray:
    """Euclidean distance (px) of each pixel to the nearest pixel on either side of a step of
    more than ``step`` px between horizontally or vertically adjacent known disparities."""
    jump = np.zeros(disparity.shape, bool)
    with np.errstate(invalid="ignore"):
        dx = np.abs(np.diff(disparity, axis=1)) > step
        dy = np.abs(np.diff(disparity, axis=0)) > step
    jump[:, :-1] |= dx
    jump[:, 1:] |= dx
    jump[:-1] |= dy
    jump[1:] |= dy
    if not jump.any():
        return np.full(disparity.shape, np.inf, np.float32)
    return distance_transform_edt(~jump).astype(np.float32)


def disparity_range(s: StereoSample) -> tuple[int, int]:
    """The truth's range widened by 2 px, as the evaluation scripts search it."""
    return int(np.floor(np.nanmin(s.disparity))) - 2, int(np.ceil(np.nanmax(s.disparity))) + 2


@torch.no_grad()
def checkpoint_cost(model: torch.nn.Module) -> CostFn:
    """Dense cost (H, W, D) of a torch feature network's cosine over disparities lo .. hi;
    cells whose right pixel falls outside the image are INVALID."""
    from training.evaluation import features

    model.eval()

    def cost(s: StereoSample, lo: int, hi: int) -> np.ndarray:
        fl, fr = features(model, s.left)[0], features(model, s.right)[0]
        _, h, w = fl.shape
        out = np.full((h, w, hi - lo + 1), INVALID, np.float32)
        for k, d in enumerate(range(lo, hi + 1)):
            a, b = max(0, d), min(w, w + d)  # left columns whose right column x - d is inside
            if a >= b:
                continue
            cos = (fl[:, :, a:b] * fr[:, :, a - d : b - d]).sum(0)
            out[:, a:b, k] = ((1.0 - cos) * 0.5).numpy()
        return out

    return cost


def pipeline_cost(name: str) -> CostFn:
    """Dense cost of one of the pipeline's matching costs (``ncc`` or a shipped model's cosine)."""

    def cost(s: StereoSample, lo: int, hi: int) -> np.ndarray:
        h, w = s.shape
        c = matching_cost.create(name)
        valid = np.ones((h, w), bool)
        c.prepare(s.left, s.right, valid, valid)
        vol = c.volume(slice(0, h), np.full((h, w), lo, np.int32), np.full((h, w), hi, np.int32))
        return vol.cost

    return cost


def _bad1(disp: np.ndarray, s: StereoSample, dist: np.ndarray) -> dict[str, tuple[int, int]]:
    """(wrong, counted) pixels overall and per band."""
    ok = np.isfinite(s.disparity) & ~s.occluded
    wrong = ok & (np.abs(disp - np.nan_to_num(s.disparity)) > 1)
    out = {"all": (int(wrong.sum()), int(ok.sum()))}
    for lo, hi in BANDS:
        band = ok & (dist >= lo) & (dist < (hi if hi is not None else np.inf))
        out[f"{lo}-{hi if hi is not None else ''}"] = (int((wrong & band).sum()), int(band.sum()))
    return out


def score(cost_fn: CostFn, samples: list[StereoSample], penalties: Penalties) -> dict[str, dict[str, float]]:
    """{"wta": {band: bad-1 %}, "sgm": {band: bad-1 %}} pooled over ``samples``."""
    tally: dict[str, dict[str, list[int]]] = {"wta": {}, "sgm": {}}
    for s in samples:
        lo, hi = disparity_range(s)
        cost = cost_fn(s, lo, hi)
        dist = jump_distance(s.disparity)
        h, w, _ = cost.shape
        vol = BandedVolume(cost, np.full((h, w), lo, np.int32))
        agg = aggregate(vol, penalties, guide=s.left.astype(np.float32))
        for kind, c in (("wta", cost), ("sgm", agg)):
            disp = (np.argmin(np.where(c < INVALID_THRESHOLD, c, np.float32(np.inf)), axis=2) + lo).astype(np.float32)
            for band, (bad, n) in _bad1(disp, s, dist).items():
                t = tally[kind].setdefault(band, [0, 0])
                t[0] += bad
                t[1] += n
    return {kind: {b: round(100.0 * bad / max(n, 1), 2) for b, (bad, n) in t.items()} for kind, t in tally.items()}


def card_penalties(models_dir: Path, name: str = "msaff") -> Penalties:
    """The cosine's SGM penalties from a shipped card, else ``DEFAULT_PENALTIES``."""
    path = models_dir / f"{name}.card.json"
    if path.is_file():
        entry = json.loads(path.read_text()).get("sgm", {}).get("cosine")
        if entry:
            return Penalties(**entry["penalties"])
    return DEFAULT_PENALTIES


def evaluation_sets(middlebury_root: str | None) -> dict[str, list[StereoSample]]:
    from training.data.validation import validation_set

    sets = {"validation": validation_set()}
    if middlebury_root:
        from training.data import middlebury

        sets["training scenes"] = [middlebury.load(middlebury_root, n) for n in TRAINING_SCENES]
    return sets


def select(
    checkpoints: list[Path],
    middlebury_root: str | None,
    references: list[str],
    models_dir: Path,
    out: Path | None = None,
    log=print,
) -> dict:
    """Score each checkpoint and reference; returns the report (the pick under ``best``)."""
    from service.pipeline.config import MatchConfig
    from training.evaluation import load_checkpoint

    penalties = card_penalties(models_dir)
    sets = evaluation_sets(middlebury_root)
    report: dict = {"penalties": penalties.__dict__, "bands": [f"{a}-{b or ''}" for a, b in BANDS], "rows": {}}
    candidates: list[tuple[str, CostFn, Penalties]] = [
        (f"reference {r}", pipeline_cost(r), MatchConfig().penalties if r == "ncc" else card_penalties(models_dir, r))
        for r in references
    ]
    for path in checkpoints:
        model, _, state = load_checkpoint(path)
        candidates.append((f"{path} (step {state['step']})", checkpoint_cost(model), penalties))
    for label, fn, pen in candidates:
        row: dict[str, Any] = {name: score(fn, samples, pen) for name, samples in sets.items()}
        row["mean_sgm"] = round(float(np.mean([r["sgm"]["all"] for r in row.values()])), 2)
        report["rows"][label] = row
        log(_line(label, row))
    picks = [k for k in report["rows"] if not k.startswith("reference ")]
    if picks:
        report["best"] = min(picks, key=lambda k: report["rows"][k]["mean_sgm"])
        log(f"best checkpoint: {report['best']}")
    if out is not None:
        out.write_text(json.dumps(report, indent=2) + "\n")
    return report


def _line(label: str, row: dict) -> str:
    parts = []
    for name, r in row.items():
        if name == "mean_sgm":
            continue
        bands = " ".join(f"{r['sgm'][b]:5.1f}" for b in r["sgm"] if b != "all")
        parts.append(f"{name}: WTA {r['wta']['all']:5.2f} SGM {r['sgm']['all']:5.2f} [by band {bands}]")
    return f"{label}\n    " + "\n    ".join(parts)
