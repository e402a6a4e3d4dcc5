"""D1/D2/D3 on the held-out synthetic aerial set: our pipelines next to OpenCV SGBM.

The set is ``training.evaluation.held_out_aerial()``: 6 procedural aerial scenes of 256 x 320,
seed 12345, which no training run, calibration or tuning uses. Same error measure as
``benchmarks.eval_middlebury`` (non-occluded pixels with known truth; holes count as errors),
pooled over the scenes. Each method gets the scene's true range widened by 2 px on each side.

Run: ``python -m benchmarks.eval_aerial [--models ncc msaff msaff/cosine@int8:paper]`` (needs the
training extra, which draws the scenes). Methods are ``benchmarks.eval_middlebury.parse_spec``
specs; ``msaff`` alone runs its card's defaults.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from benchmarks.eval_middlebury import errors, parse_spec
from benchmarks.peers import sgbm
from service.pipeline.matcher import match


def evaluate(models: tuple[str, ...] = ("ncc", "msaff"), count: int = 6) -> dict[str, dict[str, float]]:
    """Pooled D1/D2/D3 per method (deepsim_<model>, sgbm) over the held-out aerial scenes."""
    from training.evaluation import held_out_aerial

    scenes = held_out_aerial(count=count)
    methods = [f"deepsim_{m}" for m in models] + ["sgbm"]
    disp: dict[str, list[np.ndarray]] = {m: [] for m in methods}
    truth, region = [], []
    for s in scenes:
        lo = int(np.floor(np.nanmin(s.disparity))) - 2
        hi = int(np.ceil(np.nanmax(s.disparity))) + 2
        for model in models:
            cfg = parse_spec(model)
            disp[f"deepsim_{model}"].append(match(s.left, s.right, lo, hi, config=cfg).disparity)
        to8 = lambda x: np.clip(x * 255.0 + 0.5, 0, 255).astype(np.uint8)  # noqa: E731
        disp["sgbm"].append(sgbm(to8(s.left), to8(s.right), lo, hi))
        truth.append(s.disparity)
        region.append(~s.occluded)
    flat = lambda xs: np.concatenate([x.ravel() for x in xs])  # noqa: E731
    return {m: errors(flat(disp[m]), flat(truth), flat(region)) for m in methods}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--models", nargs="*", default=["ncc", "msaff"])
    ap.add_argument("--count", type=int, default=6)
    ap.add_argument("--json", help="also write the result to this file")
    args = ap.parse_args()
    res = evaluate(tuple(args.models), args.count)
    print(f"held-out synthetic aerial set ({args.count} scenes, seed 12345): D1 / D2 / D3 %")
    for m, e in res.items():
        print(f"{m:<22} {e['D1']:6.2f} {e['D2']:6.2f} {e['D3']:6.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
