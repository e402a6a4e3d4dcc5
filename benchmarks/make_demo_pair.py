"""Write a synthetic epipolar pair (8-bit TIFF) with its true disparity: ``python -m benchmarks.make_demo_pair DIR``."""

from __future__ import annotations

import argparse
from pathlib import Path

import tifffile

from service.synthetic import random_dot_scene


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("out")
    ap.add_argument("--size", type=int, default=384)
    ap.add_argument("--depth", type=float, default=0.8, help="disparity scale (1 = about -9..14 px)")
    ap.add_argument("--bits", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    s = random_dot_scene(args.size, seed=args.seed, depth=args.depth)
    left, right = s.as_uint(args.bits)
    tifffile.imwrite(out / "left.tif", left, compression="zlib")
    tifffile.imwrite(out / "right.tif", right, compression="zlib")
    tifffile.imwrite(out / "truth_disparity.tif", s.disparity)
    tifffile.imwrite(out / "truth_occlusion.tif", s.occluded.astype("uint8"))
    print(f"wrote {out}/left.tif, right.tif, truth_disparity.tif, truth_occlusion.tif")


if __name__ == "__main__":
    main()
