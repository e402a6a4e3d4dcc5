"""Grid search of SGM penalties for one of our models on Middlebury training scenes (never cones,
which validates the learned models). Run: ``python -m benchmarks.tune_penalties --model msaff``."""

from __future__ import annotations

import argparse
import dataclasses
import itertools

from benchmarks.eval_middlebury import evaluate
from service.pipeline.matcher import MatchConfig
from service.pipeline.sgm import Penalties


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", default="../shared/data/middlebury-v2")
    ap.add_argument("--model", default="msaff")
    ap.add_argument("--scenes", nargs="*", default=["tsukuba", "venus", "teddy"])
    ap.add_argument("--p1", nargs="*", type=float, default=[0.1, 0.2, 0.4])
    ap.add_argument("--p2", nargs="*", type=float, default=[0.5, 1.0, 2.0])
    args = ap.parse_args()
    key = "learned_penalties" if args.model != "ncc" else "penalties"
    results = []
    for p1, p2 in itertools.product(args.p1, args.p2):
        if p2 < p1:
            continue
        pen = Penalties(p1=p1, p2=p2, adaptive=True, alpha=0.1 * p2, beta=0.1, gamma=0.3 * p2)
        cfg = dataclasses.replace(MatchConfig(), **{key: pen})
        rows = evaluate(args.data, args.scenes, cfg, models=(args.model,))
        d1 = [r[f"deepsim_{args.model}"]["D1"] for r in rows]
        results.append((sum(d1) / len(d1), p1, p2, d1))
        print(f"P1 {p1:<5} P2 {p2:<5} D1 {d1} mean {sum(d1) / len(d1):.2f}", flush=True)
    best = min(results)
    print(f"best: P1 {best[1]} P2 {best[2]} mean D1 {best[0]:.2f} on {', '.join(args.scenes)}")


if __name__ == "__main__":
    main()
