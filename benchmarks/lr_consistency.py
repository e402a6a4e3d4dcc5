"""Left-right consistency of our methods on the real pairs without ground truth of
``../shared/data/unlabeled`` (looking only: nothing here is scored against a truth or tuned on).

Each method matches the pair, then the mirrored pair (flipped right image as the left, flipped
left as the right, same range), whose disparity flipped back is the right view's. A left pixel is
consistent when its right match ``x - d`` carries a disparity within 1 px of its own
(``service.pipeline.validation.left_right_check``). A share far below another method's on the
same pair flags a gross failure on that imagery; a higher share is no proof of accuracy (a
method can be consistently wrong).

Run: ``python -m benchmarks.lr_consistency [--group aerial] [--pairs NAME ...] [--methods ncc fusion:0]``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from benchmarks.adaptation_real import ETH3D_RANGE, RANGES
from benchmarks.eval_middlebury import parse_spec
from service.pipeline.matcher import match
from service.pipeline.validation import left_right_check
from service.run import Pair, read_pair


def consistency(pair: Pair, lo: int, hi: int, spec: str) -> tuple[float, float]:
    """(% of valid left pixels consistent, % mismatched) of method ``spec`` on one pair."""
    cfg = parse_spec(spec)
    d_left = match(pair.left_grey, pair.right_grey, lo, hi, pair.left_valid, pair.right_valid, cfg).disparity
    mirrored = match(
        pair.right_grey[:, ::-1].copy(),
        pair.left_grey[:, ::-1].copy(),
        lo,
        hi,
        pair.right_valid[:, ::-1].copy(),
        pair.left_valid[:, ::-1].copy(),
        cfg,
    ).disparity
    occluded, mismatched = left_right_check(d_left, mirrored[:, ::-1], 1.0)
    have = np.isfinite(d_left)
    return 100.0 * float(1.0 - (occluded | mismatched)[have].mean()), 100.0 * float(mismatched[have].mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", default="../shared/data/unlabeled", help="folder of the unlabeled groups")
    ap.add_argument("--group", default="aerial", help="aerial or eth3d")
    ap.add_argument("--limit", type=int, help="the first N pairs of the group only")
    ap.add_argument("--pairs", nargs="+", help="these pairs of the group only (folder names)")
    ap.add_argument("--margin", type=int, default=8, help="px added on both sides of each pair's estimated range")
    ap.add_argument("--methods", nargs="+", default=["ncc", "fusion:0"], help="method specs (make eval's)")
    args = ap.parse_args()
    root = Path(args.data) / args.group
    if not root.is_dir():
        raise SystemExit(f"no folder {root}: give --data, the folder holding aerial/ and eth3d/")
    pairs = sorted(p for p in root.iterdir() if (p / "left.png").is_file())
    if args.pairs:
        unknown = sorted(set(args.pairs) - {p.name for p in pairs})
        if unknown:
            raise SystemExit(f"no pair {', '.join(unknown)} in {root}")
        pairs = [p for p in pairs if p.name in args.pairs]
    pairs = pairs[: args.limit]
    print(f"{'pair':16s} {'range':>9s} " + " ".join(f"{m:>22s}" for m in args.methods))
    print(f"{'':16s} {'':9s} " + " ".join(f"{'consistent / mismatched':>22s}" for _ in args.methods))
    for p in pairs:
        lo, hi = RANGES.get(p.name) or ETH3D_RANGE[p.name[-1]]
        lo, hi = lo - args.margin, hi + args.margin
        pair = read_pair(p / "left.png", p / "right.png")
        cells = [consistency(pair, lo, hi, m) for m in args.methods]
        row = " ".join(f"{c:>13.2f} / {x:6.2f}" for c, x in cells)
        print(f"{p.name:16s} {f'{lo}..{hi}':>9s} {row}", flush=True)


if __name__ == "__main__":
    main()
