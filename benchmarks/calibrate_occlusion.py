"""Calibrate the learned-similarity occlusion threshold of a model and similarity.

A matched pixel whose learned similarity at the chosen disparity is under the threshold is
flagged occluded, besides the left-right check. The threshold is chosen on a validation set
that no training run and no reported evaluation uses: procedural aerial scenes (seed 777) and
warped photographs (seed 778), by the F1 of the occlusion mask against the truth; D1 on
non-occluded pixels is reported alongside. Cones and the held-out aerial set (seed 12345) stay
out of the choice.

Run: ``python -m benchmarks.calibrate_occlusion [--model fusion] [--similarity fused] [--write-card]``
(needs the training extra); ``--write-card`` records the best threshold in the model's card
(``occlusion.<similarity>``), where the matcher takes it from unless a request sets its own.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import shlex
import sys

import numpy as np

from service.pipeline.config import MatchConfig
from service.pipeline.matcher import match
from training.data.validation import validation_set

THRESHOLDS = (0.0, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8)


def scores(samples, config: MatchConfig) -> dict:
    tp = fp = fn = 0
    bad = total = 0
    for s in samples:
        known = np.isfinite(s.disparity)
        lo = int(np.floor(np.nanmin(s.disparity))) - 2
        hi = int(np.ceil(np.nanmax(s.disparity))) + 2
        r = match(s.left, s.right, lo, hi, config=config)
        occ, truth = r.occlusion & known, s.occluded & known
        tp += int((occ & truth).sum())
        fp += int((occ & ~truth).sum())
        fn += int((~occ & truth).sum())
        ok = known & ~s.occluded
        bad += int((np.abs(r.disparity - s.disparity)[ok] > 1).sum())
        total += int(ok.sum())
    precision = tp / max(1, tp + fp)
    recall = tp / max(1, tp + fn)
    return {
        "precision": 100 * precision,
        "recall": 100 * recall,
        "f1": 100 * 2 * precision * recall / max(1e-9, precision + recall),
        "d1": 100 * bad / max(1, total),
    }


def main() -> None:
    from benchmarks.eval_middlebury import parse_spec
    from service.inference import card as card_schema
    from service.inference import registry

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--model", default="msaff")
    ap.add_argument("--similarity", default="cosine", choices=["cosine", "mlp", "fused"])
    ap.add_argument(
        "--learned-levels", default="", help="learned levels, e.g. 0, or paper (0,1,2; default: the card's)"
    )
    ap.add_argument("--thresholds", nargs="*", type=float, default=list(THRESHOLDS))
    ap.add_argument("--write-card", action="store_true", help="record the best threshold in the model's card")
    args = ap.parse_args()
    samples = validation_set()
    base = parse_spec(f"{args.model}/{args.similarity}" + (f":{args.learned_levels}" if args.learned_levels else ""))
    print(
        f"validation: {len(samples)} scenes (6 procedural aerial seed 777, 6 warped seed 778), "
        f"model {args.model}, similarity {args.similarity}"
    )
    print(f"{'threshold':>9} {'occ precision':>13} {'recall':>7} {'F1':>6} {'D1 non-occ':>10}")
    results = {}
    for tau in args.thresholds:
        sc = scores(samples, dataclasses.replace(base, learned_occlusion_similarity=tau))
        results[tau] = sc
        print(f"{tau:9.2f} {sc['precision']:13.1f} {sc['recall']:7.1f} {sc['f1']:6.1f} {sc['d1']:10.2f}", flush=True)
    best = max(results, key=lambda t: results[t]["f1"])
    print(f"best F1 at threshold {best:.2f}")
    if args.write_card:
        path = card_schema.card_path(registry.models_dir(), base.model)  # the model an old spelling runs
        card = card_schema.load(path)
        card.occlusion[args.similarity] = card_schema.OcclusionEntry.model_validate(
            {
                "threshold": best,
                "f1": round(results[best]["f1"], 1),
                "f1_without": round(results[0.0]["f1"], 1) if 0.0 in results else None,
                "d1": round(results[best]["d1"], 2),
                "command": shlex.join(["python", "-m", "benchmarks.calibrate_occlusion", *sys.argv[1:]]),
                "date": _dt.date.today().isoformat(),
            }
        )
        card_schema.save(card, path)
        print(f"recorded in {path}")


if __name__ == "__main__":
    main()
